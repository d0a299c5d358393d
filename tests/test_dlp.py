"""DLPv2 encoder (hecrl_agents.encoders.dlp): sizes, layout, rendering identities, the windowed renderer
against a naive full-canvas one, the KL terms at their priors, bad input, and a learning signal on
synthetic coloured squares."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hecrl_agents.encoders.dlp import DLP, ENTITY_DIM, DLPConfig, dlp_preset, stage_flags
from hecrl_agents.encoders.dlp_losses import beta_kl, chamfer_kl, gaussian_kl_per_image
from hecrl_agents.encoders.dlp_render import composite, crop_glimpses

SMALL = dict(image_size=32, patch_size=8, glimpse_size=8, num_particles=4)


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a shared 2-core CPU, 2 OpenMP threads stall badly when another process runs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def small_model(seed: int = 0, **kw) -> DLP:
    torch.manual_seed(seed)
    return DLP(DLPConfig(**{**SMALL, **kw}))


def square_images(n: int, size: int, rng: np.random.Generator, squares: int = 2, side: int = 6):
    """Coloured squares on a dark background; returns images (n, 3, size, size) and centres (n, squares, 2)
    in normalised (y, x). Squares do not overlap."""
    images = np.full((n, 3, size, size), 0.05, dtype=np.float32)
    centers = np.zeros((n, squares, 2), dtype=np.float32)
    for i in range(n):
        placed: list[tuple[int, int]] = []
        while len(placed) < squares:
            y, x = rng.integers(1, size - side - 1, size=2)
            if all(abs(y - py) > side + 1 or abs(x - px) > side + 1 for py, px in placed):
                placed.append((int(y), int(x)))
        for j, (y, x) in enumerate(placed):
            images[i, :, y : y + side, x : x + side] = rng.uniform(0.5, 1.0, size=3)[:, None, None]
            c = np.array([y, x]) + (side - 1) / 2
            centers[i, j] = 2 * c / (size - 1) - 1
    return torch.from_numpy(images), torch.from_numpy(centers)


# ----------------------------------------------------------------------------------------- sizes, layout


@pytest.mark.parametrize(("k", "total"), [(20, 8_006_586), (24, 9_194_798)])
def test_parameter_totals_match_the_spec(k, total):
    model = DLP(DLPConfig(num_particles=k))
    assert sum(p.numel() for p in model.parameters()) == total


def test_presets_and_config_round_trip():
    assert dlp_preset("scene").num_particles == 24
    assert dlp_preset("ppp-cube").num_particles == 20
    cfg = DLPConfig(**SMALL)
    assert DLPConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        DLPConfig.from_dict({**cfg.to_dict(), "n_kp": 1})
    assert stage_flags(0, cfg) == (True, True) and stage_flags(1, cfg) == (False, True)
    assert stage_flags(2, cfg) == (False, False)


def test_shapes_layout_and_deterministic_encoding():
    model = small_model()
    images = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    out = model(images, deterministic=True)
    k, f = 4, 8
    assert out.proposals.shape == (3, 16, 2) and out.proposal_var.shape == (3, 16, 3)
    assert out.mu_p.shape == (3, k, 2) and out.mu_s.shape == (3, k, 2)
    assert out.mu_d.shape == (3, k) and out.z_t.shape == (3, k) and out.mu_v.shape == (3, k, f)
    assert out.z_bg.shape == (3, 1) and out.reconstruction.shape == (3, 3, 32, 32)
    ent = model.encode(images)
    assert ent.shape == (3, k, ENTITY_DIM)
    torch.testing.assert_close(ent[..., 0:2], out.mu_p)
    torch.testing.assert_close(ent[..., 2:4], out.mu_s)
    torch.testing.assert_close(ent[..., 4], out.mu_d)
    torch.testing.assert_close(ent[..., 5], out.alpha_a / (out.alpha_a + out.alpha_b))
    torch.testing.assert_close(ent[..., 6:], out.mu_v)
    model.train()
    assert torch.equal(model.encode(images), ent)  # deterministic whatever the mode
    model.eval()
    assert torch.equal(model.encode(images), ent)
    # selection order: ascending score; a larger K keeps the same first particles
    more = model.encode(images, num_particles=6)
    torch.testing.assert_close(more[:, :k], ent)
    assert model.encode(images[:0]).shape == (0, k, ENTITY_DIM)


def test_chunking_does_not_change_results():
    images = torch.rand(5, 3, 32, 32, generator=torch.Generator().manual_seed(7))
    one, many = small_model(chunk_size=1), small_model(chunk_size=8)
    torch.testing.assert_close(one.encode(images), many.encode(images), atol=1e-5, rtol=1e-5)


def test_batch_loss_is_the_mean_of_per_image_losses():
    # What hecrl-train encoder's micro-batches rely on: every term is a batch mean of per-image values
    # (GroupNorm is per image), so gradients accumulated over parts equal the whole batch's. Checked on
    # the deterministic pass (the stochastic one draws its noise in another layout per part).
    images = torch.rand(4, 3, 32, 32, generator=torch.Generator().manual_seed(7))
    model = small_model()

    def objective(x):
        return model._objective(x, model(x, deterministic=True), warmup=False)

    model.zero_grad()
    loss, logs = objective(images)
    loss.backward()
    whole = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    per_image = [objective(images[i : i + 1]) for i in range(4)]
    (sum(part for part, _ in per_image) / 4).backward()
    for a, b in zip(whole, [p.grad for p in model.parameters()], strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    assert logs["rec"] == pytest.approx(np.mean([log["rec"] for _, log in per_image]), rel=1e-5)


def test_sampling_uses_the_generator():
    model = small_model()
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    a, _ = model.loss(images, noisy=True, generator=torch.Generator().manual_seed(5))
    b, _ = model.loss(images, noisy=True, generator=torch.Generator().manual_seed(5))
    c, _ = model.loss(images, noisy=True, generator=torch.Generator().manual_seed(6))
    assert a.item() == b.item() != c.item()


def test_loss_terms_and_stages_backpropagate():
    model = small_model()
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    for warmup, noisy in ((True, True), (False, True), (False, False)):
        loss, logs = model.loss(
            images, warmup=warmup, noisy=noisy, generator=torch.Generator().manual_seed(0)
        )
        model.zero_grad()
        loss.backward()
        assert math.isfinite(loss.item()) and {"rec", "kl_chamfer", "kl_transparency", "kl_bg"} <= set(logs)
        grads = [p.grad for p in model.parameters()]
        assert all(g is None or torch.isfinite(g).all() for g in grads)
        if not warmup:  # warm-up renders no image: the background decoder gets no gradient then
            assert all(g is not None for g in grads)
    # warm-up: the prior CNN gets no gradient (anchors detached), the decoder does
    model.zero_grad()
    model.loss(images, warmup=True)[0].backward()
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in model.prior.parameters())


def test_bfloat16_autocast_runs():
    model = small_model(precision="bfloat16")
    images = torch.rand(2, 3, 32, 32)
    loss, _ = model.loss(images)
    loss.backward()
    assert torch.isfinite(loss)
    plain = small_model()
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the caller's autocast works as well
        ent = plain.encode(images)
        out = plain(images, deterministic=True)
    assert ent.dtype == torch.float32 and torch.isfinite(ent).all()
    ref = plain(images, deterministic=True)  # (bf16 may reorder near-tied candidates: compare per candidate)
    torch.testing.assert_close(out.proposals, ref.proposals, atol=0.02, rtol=0)
    torch.testing.assert_close(out.anchors, ref.anchors, atol=0.02, rtol=0)
    torch.testing.assert_close(out.reconstruction, ref.reconstruction, atol=0.02, rtol=0)


# ---------------------------------------------------------------------------------------- spec §9 checks


def test_proposals_fall_in_their_own_patches():
    model = DLP(DLPConfig())
    image = torch.zeros(1, 3, 128, 128)
    image[:, :, 50:66, 70:86] = 1.0
    out = model(image, deterministic=True)
    pix = (out.proposals[0] + 1) / 2 * 127  # (64, 2)
    rows, cols = torch.arange(64) // 8, torch.arange(64) % 8
    assert ((pix[:, 0] >= 16 * rows) & (pix[:, 0] <= 16 * rows + 15)).all()
    assert ((pix[:, 1] >= 16 * cols) & (pix[:, 1] <= 16 * cols + 15)).all()
    assert (
        out.mu_p.shape == (1, 20, 2)
        and out.mu_s.shape == (1, 20, 2)
        and out.mu_d[..., None].shape == (1, 20, 1)
    )
    assert out.z_t.shape == (1, 20) and out.mu_v.shape == (1, 20, 8) and out.mu_bg.shape == (1, 1)


def opaque_patch(color, g: int = 32) -> torch.Tensor:
    patch = torch.ones(4, g, g)
    patch[1:] = torch.tensor(color)[:, None, None]
    return patch


def test_opaque_patch_renders_as_a_box_of_its_colour():
    t = torch.tensor([0.2, -0.3])
    color = (0.9, 0.2, 0.4)
    patch = opaque_patch(color)[None, None]
    comp = composite(
        patch, t.view(1, 1, 2), torch.full((1, 1, 2), 0.25), torch.zeros(1, 1), torch.ones(1, 1), 128
    )
    center = 127 * (t + 1) / 2  # (y, x) in pixels
    fg, mbg = comp.foreground[0], comp.bg_weight[0, 0]
    inside = fg[0] > 0.5 * color[0]
    ys, xs = torch.nonzero(inside, as_tuple=True)
    box_center = torch.stack([ys.float().mean(), xs.float().mean()])
    assert (box_center - center).abs().max() < 0.6
    assert 30 <= ys.max() - ys.min() + 1 <= 33 and 30 <= xs.max() - xs.min() + 1 <= 33
    cy, cx = center.round().long()
    core = (slice(int(cy) - 12, int(cy) + 12), slice(int(cx) - 12, int(cx) + 12))
    expected_bg = 1e-5 / (torch.sigmoid(torch.tensor(0.0)) + 1e-5)
    torch.testing.assert_close(mbg[core], torch.full_like(mbg[core], expected_bg.item()), atol=1e-6, rtol=0)
    for ch in range(3):
        torch.testing.assert_close(fg[ch][core], torch.full_like(fg[ch][core], color[ch]), atol=1e-4, rtol=0)
    assert mbg[0, 0] == 1.0  # far outside the box: only background


def test_nearer_particle_takes_the_larger_share():
    patches = torch.stack([opaque_patch((1.0, 0.0, 0.0)), opaque_patch((0.0, 0.0, 1.0))])[None]
    centers = torch.tensor([[[0.0, -0.05], [0.0, 0.05]]])
    scales = torch.full((1, 2, 2), 0.25)
    for depth, nearer in ((torch.tensor([[-1.0, 1.0]]), 0), (torch.tensor([[2.0, -0.5]]), 1)):
        comp = composite(patches, centers, scales, depth, torch.ones(1, 2), 128)
        red, blue = comp.foreground[0, 0, 63, 63], comp.foreground[0, 2, 63, 63]
        shares = torch.stack([red, blue])
        assert shares.argmax() == nearer
        expected = torch.sigmoid(-depth[0]) / torch.sigmoid(-depth[0]).sum()
        torch.testing.assert_close(shares, expected, atol=1e-4, rtol=0)


def test_kl_terms_vanish_at_their_priors():
    pts = torch.rand(2, 64, 2) * 2 - 1
    assert chamfer_kl(pts, pts).abs().max() < 1e-6
    assert chamfer_kl(pts + 0.1, pts).min() > 0
    a = torch.full((3,), 0.1)
    assert beta_kl(a, a, 0.1, 0.1).abs().max() < 1e-6
    assert beta_kl(a * 5, a, 0.1, 0.1).min() > 0
    mu = torch.full((1, 20, 2), -1.46635)
    lv = torch.full((1, 20, 2), math.log(0.09))
    prior = math.log(0.1875 / (1 - 0.1875 + 1e-5))
    assert gaussian_kl_per_image(mu, lv, prior, 0.3).abs().max() < 1e-3
    assert gaussian_kl_per_image(mu + 0.3, lv, prior, 0.3).min() > 0.5


# ---------------------------------------------------------------------------- efficient == naive paths


def naive_composite(patches, centers, scales, depth, transparency, size):
    """The reference's rendering: one full canvas per particle (spec §2.10)."""
    n, k, c, g, _ = patches.shape
    sy, sx = scales[..., 0].reshape(-1), scales[..., 1].reshape(-1)
    ty, tx = centers[..., 0].reshape(-1), centers[..., 1].reshape(-1)
    zero = torch.zeros_like(sx)
    theta = torch.stack(
        [
            torch.stack([1 / (sx + 1e-9), zero, -tx / (sx + 1e-9)], -1),
            torch.stack([zero, 1 / (sy + 1e-9), -ty / (sy + 1e-9)], -1),
        ],
        1,
    )
    grid = F.affine_grid(theta, (n * k, c, size, size), align_corners=True)
    canvas = F.grid_sample(patches.reshape(n * k, c, g, g), grid, align_corners=True).clamp(0, 1)
    canvas = canvas.view(n, k, c, size, size)
    alpha = transparency[:, :, None, None, None] * canvas[:, :, :1]
    w = alpha * torch.sigmoid(-depth)[:, :, None, None, None]
    wbar = w / (w.sum(1, keepdim=True) + 1e-5)
    mask = wbar * alpha
    return (mask * canvas[:, :, 1:]).sum(1), 1 - mask.sum(1)


def random_particles(n: int, k: int, g: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    patches = torch.rand(n, k, 4, g, g, generator=gen)
    centers = torch.rand(n, k, 2, generator=gen) * 2.6 - 1.3  # some boxes partly / fully outside
    scales = torch.rand(n, k, 2, generator=gen) * 0.35 + 0.05
    depth = torch.randn(n, k, generator=gen)
    transparency = torch.rand(n, k, generator=gen)
    return patches, centers, scales, depth, transparency


@pytest.mark.parametrize("size", [64, 128])
def test_windowed_compositing_equals_full_canvas(size):
    args = random_particles(3, 7, 16, seed=size)
    leaves = [a.clone().requires_grad_() for a in args]
    comp = composite(*leaves, size)
    fg, mbg = naive_composite(*[a.detach().clone().requires_grad_() for a in args], size)
    torch.testing.assert_close(comp.foreground, fg, atol=1e-5, rtol=0)
    torch.testing.assert_close(comp.bg_weight, mbg, atol=1e-5, rtol=0)
    # the gradients agree too
    naive_leaves = [a.detach().clone().requires_grad_() for a in args]
    weights = torch.rand(fg.shape, generator=torch.Generator().manual_seed(9))
    (weights * composite(*leaves, size).foreground).sum().backward()
    (weights * naive_composite(*naive_leaves, size)[0]).sum().backward()
    for ours, ref in zip(leaves, naive_leaves, strict=True):
        torch.testing.assert_close(ours.grad, ref.grad, atol=1e-4, rtol=1e-3)
    full = composite(*args, size, full_canvas=True)
    torch.testing.assert_close(full.foreground, fg, atol=1e-5, rtol=0)


def test_batch_indexed_crops_equal_per_particle_crops():
    gen = torch.Generator().manual_seed(4)
    images = torch.rand(2, 3, 40, 40, generator=gen)
    centers = torch.rand(2, 5, 2, generator=gen) * 2.4 - 1.2
    scales = torch.rand(2, 5, 2, generator=gen) * 0.4 + 0.1
    ours = crop_glimpses(images, centers, scales, 12)
    rep = images.repeat_interleave(5, dim=0)  # the reference: one image copy per particle
    sy, sx = scales[..., 0].reshape(-1), scales[..., 1].reshape(-1)
    ty, tx = centers[..., 0].reshape(-1), centers[..., 1].reshape(-1)
    zero = torch.zeros_like(sx)
    theta = torch.stack([torch.stack([sx, zero, tx], -1), torch.stack([zero, sy, ty], -1)], 1)
    grid = F.affine_grid(theta, (10, 3, 12, 12), align_corners=True)
    ref = F.grid_sample(rep, grid, align_corners=True).view(2, 5, 3, 12, 12)
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------------- bad input


def test_bad_input_errors():
    model = small_model()
    with pytest.raises(ValueError, match="image size"):
        model.encode(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="channels-last"):
        model(torch.rand(1, 32, 32, 3))
    with pytest.raises(ValueError, match="divide by 255"):
        model(torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8))
    with pytest.raises(ValueError, match="4-D"):
        model.encode(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="num_particles"):
        model.encode(torch.rand(1, 3, 32, 32), num_particles=17)
    with pytest.raises(ValueError, match="particles must be"):
        model.decode_particles(torch.rand(1, 4, 13), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="num_particles"):
        DLPConfig(num_particles=65)


def test_decode_particles_any_number_of_particles():
    model = small_model()
    images = torch.rand(2, 3, 32, 32)
    ent = model.encode(images)
    bg = model.background_latent(images)
    torch.testing.assert_close(model.decode_particles(ent, bg), model.reconstruct(images).clamp(0, 1))
    more = torch.cat([ent, ent[:, :3]], dim=1)  # K' = 7
    out = model.decode_particles(more, bg)
    assert out.shape == (2, 3, 32, 32) and out.min() >= 0 and out.max() <= 1


# --------------------------------------------------------------------------------------- learning signal


TINY = dict(
    patch_size=8, glimpse_size=8, num_particles=4, prior_channels=(8, 16, 32), bg_channels=(8, 16, 32),
    glimpse_maps=16, projection_dim=64, hidden_dims=(64, 64), bg_hidden_dims=(64, 32), decoder_hidden=64,
    decoder_channels=(16, 32, 32, 16), bg_decoder_mlp=(16, 32), bg_decoder_channels=(16, 16, 16),
)  # fmt: skip
"""The architecture at 32 x 32 with narrow layers: the learning tests run in seconds per hundred steps."""


def train_on_squares(steps: int, batch: int, lr: float, warmup: int, noisy: int, seed: int = 0):
    """Train the tiny model on 64 images of two coloured squares; returns the model, the data, the
    deterministic reconstruction error before and after, and the logged losses per step."""
    rng = np.random.default_rng(seed)
    images, centers = square_images(64, 32, rng)
    torch.manual_seed(seed)
    model = DLP(DLPConfig(image_size=32, **TINY))
    opt = torch.optim.Adam(model.parameters(), lr=lr, eps=1e-4)
    gen = torch.Generator().manual_seed(seed)
    before = ((model.reconstruct(images) - images) ** 2).mean().item()
    logs = []
    for step in range(steps):
        x = images[torch.randint(0, 64, (batch,), generator=gen)]
        loss, log = model.loss(x, warmup=step < warmup, noisy=step < noisy, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        logs.append(log)
    after = ((model.reconstruct(images) - images) ** 2).mean().item()
    return model, images, centers, before, after, logs


def squares_found(model: DLP, images: torch.Tensor, centers: torch.Tensor, radius: float = 3.0) -> float:
    """Fraction of squares with a particle of transparency > 0.5 within ``radius`` pixels of the centre."""
    ent = model.encode(images)
    pos, transparency = ent[..., :2], ent[..., 5]
    dist = torch.cdist(centers, pos) * (images.shape[-1] - 1) / 2  # (N, squares, K) pixels
    dist = torch.where(transparency[:, None, :] > 0.5, dist, torch.full_like(dist, float("inf")))
    return (dist.min(-1).values < radius).float().mean().item()


def test_training_on_squares_learns_quickly():
    """Fast variant (~10 s): the warm-up stage teaches the particle path (glimpse -> features -> decoded
    patch) to reconstruct glimpses, and the full reconstruction error drops by a clear factor."""
    _, _, _, before, after, logs = train_on_squares(150, 8, 2e-3, warmup=60, noisy=100)
    glimpse_rec = [log["rec"] for log in logs[:60]]
    assert np.mean(glimpse_rec[:5]) / np.mean(glimpse_rec[-5:]) >= 3.0, glimpse_rec
    assert before / after >= 3.0, (before, after)


@pytest.mark.slow
def test_training_on_squares_reconstructs_and_finds_them():
    """The reference's initialisation and stages (warm-up, noisy, normal) for 1000 steps: ~100 s. The
    particles end up on the squares."""
    model, images, centers, before, after, _ = train_on_squares(1000, 16, 1e-3, warmup=200, noisy=400)
    assert before / after >= 10.0, (before, after)
    assert squares_found(model, images, centers) >= 0.9
