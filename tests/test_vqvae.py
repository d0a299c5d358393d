"""VQ-VAE (spec encoders.md section 5): size, latent layout, decoding, a learning signal, the opt-in loss."""

import numpy as np
import pytest
import torch

from hecrl_agents.encoders.vqvae import VQVAE, VQVAEConfig, count_parameters

TINY = dict(
    image_size=32,
    base_channels=8,
    channel_mult=(1, 2, 2, 2),
    num_res_blocks=1,
    attn_resolutions=(8,),
    z_channels=16,
    embed_dim=4,
    codebook_size=64,
    groups=4,
)


def test_reference_size_and_latent_layout():
    torch.manual_seed(0)
    model = VQVAE(VQVAEConfig())
    assert count_parameters(model) == 17_008_211  # spec 7.2 (trainable, no LPIPS)
    assert count_parameters(model.encoder) == 6_938_880 and count_parameters(model.decoder) == 10_032_323
    assert model.config.latent_shape == (16, 8, 8) and model.latent_dim == 1024
    x = torch.rand(1, 3, 128, 128)
    flat = model.eval().encode(x)
    assert flat.shape == (1, 1024) and flat.dtype == torch.float32
    # channel-major: the 16 numbers at each of the 64 grid cells form one codebook vector
    cells = flat.reshape(16, 64).t()
    codebook = model.quantizer.codebook.weight
    assert torch.cdist(cells, codebook).min(dim=1).values.max() < 1e-6


def test_decode_latent_shape_and_range():
    model = VQVAE(VQVAEConfig(**TINY)).eval()
    side = model.config.latent_side
    assert side == 4 and model.latent_dim == 4 * 4 * 4
    huge = torch.full((3, model.latent_dim), 50.0)  # far outside the codebook: no [-1, 1] clamp of latents
    images = model.decode_latent(huge)
    assert images.shape == (3, 3, 32, 32) and images.min() >= 0.0 and images.max() <= 1.0
    assert model.reconstruct(torch.rand(2, 3, 32, 32)).shape == (2, 3, 32, 32)
    with pytest.raises(ValueError, match=r"expected \(N, 64\)"):
        model.decode_latent(torch.zeros(2, 63))
    with pytest.raises(ValueError, match=r"expects \(N, 3, 32, 32\)"):
        model.encode(torch.zeros(2, 32, 32, 3))


def test_image_input_contract_is_dlps():
    # float (N, 3, S, S) in [0, 1]; integer tensors are refused (as DLP does), other floats are cast.
    from hecrl_agents.encoders.dlp import DLP, DLPConfig

    vqvae = VQVAE(VQVAEConfig(**TINY)).eval()
    dlp = DLP(DLPConfig(image_size=32, patch_size=8, glimpse_size=8, num_particles=4)).eval()
    frames = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    for call in (vqvae.encode, vqvae.reconstruct, vqvae.loss, dlp.encode):
        with pytest.raises(ValueError, match=r"dtype torch.uint8; the .* expects \(N, 3, 32, 32\) float"):
            call(frames)
        with pytest.raises(ValueError, match="divide by 255"):
            call(frames.long())
        with pytest.raises(TypeError, match="must be a torch.Tensor; got ndarray"):
            call(frames.numpy())
    x = frames.float() / 255
    assert torch.equal(vqvae.encode(x.double()), vqvae.encode(x))
    assert torch.equal(dlp.encode(x.double()), dlp.encode(x))


def test_loss_decreases_on_a_tiny_batch():
    torch.manual_seed(0)
    model = VQVAE(VQVAEConfig(**TINY))
    g = torch.Generator().manual_seed(1)
    images = torch.zeros(4, 3, 32, 32)
    for i in range(4):  # coloured squares on black
        r, c = torch.randint(0, 20, (2,), generator=g).tolist()
        images[i, i % 3, r : r + 12, c : c + 12] = 1.0
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        loss, terms = model.loss(images)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        first = terms["l1"] if first is None else first
    assert set(terms) == {"l1", "vq", "loss"}
    assert terms["l1"] < 0.3 * first


def test_perceptual_loss_is_opt_in_and_never_downloads(tmp_path):
    with pytest.raises(
        FileNotFoundError, match=r"perceptual_weights='/nonexistent/vgg16.pth' does not exist"
    ):
        VQVAE(VQVAEConfig(**TINY, perceptual_weights="/nonexistent/vgg16.pth"))
    from hecrl_agents.encoders.perceptual import _vgg16_features

    torch.manual_seed(0)
    weights = tmp_path / "vgg16.pth"
    torch.save({f"features.{k}": v for k, v in _vgg16_features().state_dict().items()}, weights)
    model = VQVAE(VQVAEConfig(**TINY, perceptual_weights=str(weights)))
    assert not any("features" in k for k in model.state_dict())  # the frozen VGG is not saved
    loss, terms = model.loss(torch.rand(2, 3, 32, 32))
    assert "perceptual" in terms and np.isfinite(terms["perceptual"]) and loss.requires_grad
    # A frozen encoder never needs the weights file: a checkpoint loads on a machine without it.
    from hecrl_agents.encoders.base import load_encoder, save_checkpoint

    save_checkpoint(tmp_path / "enc.pt", model)
    weights.unlink()
    frozen, _ = load_encoder(tmp_path / "enc.pt")
    assert frozen.encode(torch.rand(1, 3, 32, 32)).shape == model.encode(torch.rand(1, 3, 32, 32)).shape
    bad = tmp_path / "other.pth"
    torch.save({"conv.weight": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match="is not a VGG16 state dict"):
        VQVAE(VQVAEConfig(**TINY, perceptual_weights=str(bad)))


def test_config_errors_name_the_value():
    with pytest.raises(ValueError, match=r"image_size=100 is not divisible by 16"):
        VQVAEConfig(image_size=100)
    with pytest.raises(ValueError, match=r"not divisible by groups=32"):
        VQVAEConfig(base_channels=8)
    with pytest.raises(ValueError, match=r"unknown VQ-VAE config keys \['colour'\]"):
        VQVAEConfig.from_dict({"colour": 1})
    assert VQVAEConfig.from_dict(VQVAEConfig(**TINY).to_dict()) == VQVAEConfig(**TINY)
