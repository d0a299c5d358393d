"""Pixels -> encoder -> latent dataset -> agents, and the same encoding online (hecrl_agents.encoders)."""

import json
import os
import signal

import numpy as np
import pytest
import torch

from hecrl_agents.config import ConfigError, build_config
from hecrl_agents.encoders import (
    EncoderError,
    FrozenEncoder,
    encode_observation,
    images_to_tensor,
    load_encoder,
    make_encoder,
    save_checkpoint,
)
from hecrl_agents.encoders.config import build_encoder_config
from hecrl_agents.encoders.frames import ImageStream
from hecrl_agents.encoders.latent_dataset import encode_dataset
from hecrl_agents.encoders.training import EncoderTrainer
from hecrl_agents.encoders.wrapper import EncodedObservation, encoded_env
from hecrl_agents.normalizer import ObsNormalizer
from hecrl_data.collect import CollectConfig, collect, episode_seeds
from hecrl_data.dataset import Dataset, episode_path
from hecrl_data.envs import make_env
from hecrl_data.sampler import GoalConditionedSampler, SamplerConfig

SIZE = 32
ENV = "HECRL/PPP-Cube-1-v0"
TINY_VQ = {
    "image_size": SIZE,
    "base_channels": 8,
    "channel_mult": [1, 2, 2, 2],
    "num_res_blocks": 1,
    "attn_resolutions": [8],
    "z_channels": 16,
    "embed_dim": 4,
    "codebook_size": 64,
    "groups": 4,
}
TINY_DLP = {"image_size": SIZE, "patch_size": 8, "num_particles": 4, "glimpse_size": 8}
TINY_TRAIN = ["steps=3", "batch_size=4", "log_every=1", "val_every=3", "val_images=4", "image_every=3"]
TINY_TRAIN += ["image_count=2", "checkpoint_every=1", "block_images=16", "steps_per_epoch=2"]
TINY_TRAIN += ["warmup_steps=1", "noisy_steps=2"]  # DLP: every stage, and a learning-rate step, in 3 updates


def _has_dlp() -> bool:
    try:
        import hecrl_agents.encoders.dlp  # noqa: F401
    except ImportError:
        return False
    return True


NO_DLP = pytest.mark.skipif(not _has_dlp(), reason="no dlp.py yet")
KINDS = ["vqvae", pytest.param("dlp", marks=NO_DLP)]
TINY = {"vqvae": TINY_VQ, "dlp": TINY_DLP}


@pytest.fixture(scope="module")
def pixels(tmp_path_factory):
    out = tmp_path_factory.mktemp("pixels") / "ppp1"
    config = CollectConfig(
        env=ENV,
        episodes=2,
        out=out,
        episode_length=5,
        seed=0,
        val_fraction=0.5,
        obs_type="pixels",
        env_kwargs={"image_size": SIZE},
    )
    return collect(config)


def _checkpoint(tmp_path, kind: str, env_id: str = f"hecrl_envs:{ENV}", **config) -> str:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = make_encoder(kind, {**TINY[kind], **config})
    path = tmp_path / f"{kind}.pt"
    save_checkpoint(path, model, step=0, env_id=env_id, views=2)
    return str(path)


@pytest.fixture(scope="module", params=KINDS)
def latents(request, pixels, tmp_path_factory):
    kind = request.param
    folder = tmp_path_factory.mktemp(f"latent_{kind}")
    checkpoint = _checkpoint(folder, kind)
    # fp32: batch-size independent to ~1e-7 (bf16 results move by ~1e-3 with oneDNN's per-batch kernels)
    latent = encode_dataset(checkpoint, pixels.root, folder / "latent", batch_size=5, precision="fp32")
    return kind, checkpoint, latent


# ----- bad input -----
def test_images_to_tensor_checks_size_channels_and_dtype():
    frames = np.zeros((2, 2, SIZE, SIZE, 3), dtype=np.uint8)
    x = images_to_tensor(frames, SIZE)
    assert x.shape == (4, 3, SIZE, SIZE) and x.dtype == torch.float32
    with pytest.raises(EncoderError, match=r"images of 64x64 pixels; the encoder takes 32x32"):
        images_to_tensor(np.zeros((1, 64, 64, 3), np.uint8), SIZE)
    with pytest.raises(EncoderError, match=r"channels first\? pass frames channels last"):
        images_to_tensor(np.zeros((1, 3, SIZE, SIZE), np.uint8), SIZE)
    with pytest.raises(EncoderError, match=r"dtype float32; expected uint8"):
        images_to_tensor(np.zeros((1, SIZE, SIZE, 3), np.float32), SIZE)


def test_checkpoint_of_another_env_or_k_is_refused(tmp_path):
    path = _checkpoint(tmp_path, "vqvae", env_id="hecrl_envs:HECRL/Push-Tetris-3-v0")
    with pytest.raises(EncoderError, match=r"was trained on 'hecrl_envs:HECRL/Push-Tetris-3-v0' images, not"):
        load_encoder(path, expect_env_id=f"hecrl_envs:{ENV}")
    model, checkpoint = load_encoder(path, expect_env_id="HECRL/Push-Tetris-3-v0")  # module prefix ignored
    assert model.kind == "vqvae" and not model.training and checkpoint["views"] == 2
    with pytest.raises(EncoderError, match=r"holds a vqvae encoder; expected a dlp encoder"):
        load_encoder(path, expect_kind="dlp")
    with pytest.raises(FileNotFoundError, match=r"encoder checkpoint .* does not exist"):
        load_encoder(tmp_path / "missing.pt")
    if _has_dlp():
        dlp = _checkpoint(tmp_path, "dlp")
        with pytest.raises(EncoderError, match=r"dlp encoder with 4 particles per view; expected 6"):
            load_encoder(dlp, expect_num_particles=6)


def test_encoder_config_errors():
    with pytest.raises(ConfigError, match=r"unknown model key 'vqvae.base_channel'; did you mean"):
        build_encoder_config(None, ["model=vqvae", "vqvae.base_channel=8"])
    with pytest.raises(ConfigError, match=r"are for another model than model=vqvae"):
        build_encoder_config(None, ["model=vqvae", "dlp.num_particles=8"])
    with pytest.raises(ConfigError, match=r"unknown encoder preset 'ppp-cube/vqva'; did you mean"):
        build_encoder_config(None, ["preset=ppp-cube/vqva"])
    train, model = build_encoder_config(None, ["preset=ppp-cube/vqvae", "vqvae.channel_mult=1,2,2,2,4"])
    assert train.model == "vqvae" and model.channel_mult == (1, 2, 2, 2, 4)
    assert train.steps == 150 * train.steps_per_epoch


# ----- the image stream -----
def test_image_stream_sees_every_frame_once_per_epoch_and_resumes(pixels):
    stream = ImageStream(pixels, "train", batch_size=5, seed=3, block_images=8)
    assert stream.epoch_images == 2 * 6 * 2  # 2 episodes of 5 steps: 6 frames x 2 views each, none dropped
    frames = np.concatenate([pixels.episode(i)["observations/observation"] for i in (0, 1)])
    frames = frames.reshape(-1, SIZE, SIZE, 3)
    epoch = np.concatenate([stream.next_batch() for _ in range(6)])[: stream.epoch_images]
    as_bytes = sorted(f.tobytes() for f in epoch)
    assert as_bytes == sorted(f.tobytes() for f in frames)
    state = stream.state()
    ahead = [stream.next_batch() for _ in range(4)]
    again = ImageStream(pixels, "train", batch_size=5, seed=3, block_images=8)
    again.set_state(state)
    assert all(
        np.array_equal(a, b) for a, b in zip(ahead, [again.next_batch() for _ in range(4)], strict=True)
    )
    stream.close()
    again.close()


# ----- latent datasets -----
def test_latent_dataset_round_trip(latents, pixels):
    kind, checkpoint, dataset = latents
    keys = dataset.keys()
    obs = keys["observations/observation"]
    expected = [2 * 4, 14] if kind == "dlp" else [2 * 4 * 4 * 4]  # views x (K or C x h x w)
    assert obs == {"shape": expected, "dtype": "<f4"} and keys["observations/goal"] == obs
    meta = dataset.metadata["encoder"]
    assert meta["kind"] == kind and meta["checkpoint"].endswith(f"{kind}.pt") and len(meta["sha256"]) == 64
    assert dataset.env_kwargs == pixels.env_kwargs and dataset.env_kwargs["obs_type"] == "pixels"
    assert dataset.episodes("train") == [0, 1] and dataset.episodes("val") == [0]
    assert dataset.validate() == []
    latent, source = dataset.episode(0), pixels.episode(0)
    for key in source:
        if not key.startswith(("observations/observation", "observations/goal")):
            np.testing.assert_array_equal(latent[key], source[key])
    encoder = FrozenEncoder(load_encoder(checkpoint)[0], precision=meta["precision"])
    np.testing.assert_allclose(
        latent["observations/goal"][0], encode_observation(encoder, source["observations/goal"][0]), atol=1e-5
    )

    sampler = GoalConditionedSampler(dataset, SamplerConfig(batch_size=8, subgoal_steps=2), seed=0)
    batch = sampler.sample()
    for key in ("observations", "next_observations", "value_goals", "policy_goals", "subgoals"):
        assert batch[key].shape == (8, *expected) and batch[key].dtype == np.float32
    frames, _ = dataset.load(["observations/observation"])
    normalizer = ObsNormalizer.from_frames(frames["observations/observation"])
    assert normalizer.mean.shape == (expected[-1],)  # per feature: 14 (pooled over particles) or D
    normed = normalizer(torch.from_numpy(frames["observations/observation"])).reshape(-1, expected[-1])
    flat = frames["observations/observation"].reshape(-1, expected[-1]).astype(np.float64)
    reference = np.clip((flat - flat.mean(0)) / np.sqrt(flat.var(0, ddof=1) + 1e-6), -5.0, 5.0)
    np.testing.assert_allclose(normed.numpy(), reference, atol=1e-4)  # standardised per feature
    far = normalizer(torch.full((2, expected[-1]), 1e6))
    assert torch.equal(far, torch.full_like(far, 5.0))  # and clipped at 5 standard deviations
    assert torch.allclose(normed[:, normalizer.var > 1e-4].mean(0), torch.zeros(1), atol=1e-3)


def test_float16_latent_storage(latents, pixels, tmp_path):
    kind, checkpoint, full = latents
    half = encode_dataset(
        checkpoint, pixels.root, tmp_path / "half", batch_size=5, precision="fp32", storage_dtype="float16"
    )
    for key in ("observations/observation", "observations/goal"):
        assert half.keys()[key] == {**full.keys()[key], "dtype": "<f2"}
        stored = half.episode(0)[key]
        assert stored.dtype == np.float16
        np.testing.assert_allclose(stored, full.episode(0)[key], rtol=1e-3, atol=1e-4)
    assert half.metadata["encoder"]["storage_dtype"] == "float16"
    assert full.metadata["encoder"]["storage_dtype"] == "float32"
    assert half.validate() == []
    for storage in ("ram", "memmap"):
        sampler = GoalConditionedSampler(
            half, SamplerConfig(batch_size=8, subgoal_steps=2), seed=0, storage=storage
        )
        batch = sampler.sample()
        assert sampler.observations.dtype == np.float16
        for key in ("observations", "next_observations", "value_goals", "policy_goals", "subgoals"):
            assert batch[key].dtype == np.float32
    with pytest.raises(EncoderError, match=r"storage_dtype='float16'; this run has 'float32'"):
        encode_dataset(checkpoint, pixels.root, half.root, precision="fp32")
    with pytest.raises(EncoderError, match=r"storage_dtype='bfloat16' is not one of"):
        encode_dataset(checkpoint, pixels.root, tmp_path / "x", storage_dtype="bfloat16")


def test_encoding_resumes_and_refuses_another_encoder(latents, pixels, tmp_path):
    kind, checkpoint, dataset = latents
    victim = episode_path(dataset.root, "train", 0)
    before = Dataset(dataset.root).episode(0)
    victim.unlink()
    again = encode_dataset(checkpoint, pixels.root, dataset.root, batch_size=7, precision="fp32")
    after = again.episode(0)
    assert set(before) == set(after)
    assert all(np.allclose(before[k], after[k], atol=1e-5) for k in before if before[k].dtype.kind == "f")
    with pytest.raises(
        EncoderError, match=r"holds latents made with encoder precision='fp32'; this run has 'bf16'"
    ):
        encode_dataset(checkpoint, pixels.root, dataset.root, precision="bf16")
    other = _checkpoint(
        tmp_path, kind, **({"codebook_size": 32} if kind == "vqvae" else {"num_particles": 8})
    )
    with pytest.raises(EncoderError, match=r"holds latents made with encoder sha256="):
        encode_dataset(other, pixels.root, dataset.root, precision="fp32")
    with pytest.raises(EncoderError, match=r"trained on 'HECRL/Push-Tetris"):
        encode_dataset(
            _checkpoint(tmp_path, kind, env_id="HECRL/Push-Tetris-1-v0"), pixels.root, tmp_path / "x"
        )


def test_wrapper_matches_offline_encoding(latents, pixels):
    kind, checkpoint, dataset = latents
    env = encoded_env(make_env(pixels.env_id, **pixels.env_kwargs), dataset.metadata["encoder"])
    assert isinstance(env, EncodedObservation)
    shape = tuple(dataset.keys()["observations/observation"]["shape"])
    assert env.observation_space["observation"].shape == shape
    env_seed, _ = episode_seeds(pixels.metadata["seed"], "train", 0)
    obs, _ = env.reset(seed=env_seed)
    offline = dataset.episode(0)
    np.testing.assert_allclose(obs["observation"], offline["observations/observation"][0], atol=1e-5)
    np.testing.assert_allclose(obs["goal"], offline["observations/goal"][0], atol=1e-5)
    # The views are encoded separately and concatenated, view 0 first.
    frozen = FrozenEncoder(load_encoder(checkpoint)[0])
    raw, _ = make_env(pixels.env_id, **pixels.env_kwargs).reset(seed=env_seed)
    per_view = [
        frozen.encode_images(raw["observation"][v : v + 1])[0] for v in range(len(raw["observation"]))
    ]
    np.testing.assert_allclose(obs["observation"], np.concatenate(per_view, axis=0), atol=1e-5)
    obs, *_ = env.step(offline["actions"][0])
    np.testing.assert_allclose(obs["observation"], offline["observations/observation"][1], atol=1e-5)
    np.testing.assert_array_equal(obs["achieved_goal"], offline["observations/achieved_goal"][1])
    picture = env.render_subgoal(offline["observations/goal"][0], views=[0])
    assert picture.shape == (1, SIZE, 2 * SIZE + 4, 3) and picture.dtype == np.uint8
    env.close()
    wrong = make_env(pixels.env_id, obs_type="state")
    with pytest.raises(EncoderError, match=r"make the env with obs_type='pixels'"):
        EncodedObservation(wrong, FrozenEncoder(load_encoder(checkpoint)[0]))


def test_agents_train_on_latents_and_evaluate_from_pixels(latents, tmp_path):
    from hecrl_agents.train import Trainer, load_agent

    kind, _, dataset = latents
    agent = "ec-iql" if kind == "dlp" else "gciql"
    extra = ["eit.views=2", "eit.particle_split=true", "eit.hidden_dim=32"] if kind == "dlp" else []
    config = build_config(
        overrides=[
            f"preset=ppp-cube-image/{agent}",
            f"dataset={dataset.root}",
            f"out={tmp_path / 'run'}",
            "steps=2",
            "batch_size=8",
            "eval_every=2",
            "eval.episodes=1",
            "eval.max_steps=3",
            "eval.videos=1",
            "iql.hidden_dim=16",
            "iql.num_layers=1",
            *extra,
        ]
    )
    result = Trainer(config).run()
    assert result["steps"] == 3 and (tmp_path / "run" / "eval" / "step_2" / "episode_000.mp4").is_file()
    agent_obj, checkpoint = load_agent(tmp_path / "run" / "checkpoints" / "latest.pt")
    assert checkpoint["encoder"]["sha256"] == dataset.metadata["encoder"]["sha256"]


# ----- encoder training -----
@pytest.mark.parametrize("kind", ["vqvae", pytest.param("dlp", marks=NO_DLP)])
def test_encoder_training_resumes_exactly(kind, pixels, tmp_path):
    model_keys = [
        f"{kind}.{k}={','.join(map(str, v)) if isinstance(v, list) else v}" for k, v in TINY[kind].items()
    ]
    base = [f"model={kind}", f"dataset={pixels.root}", *TINY_TRAIN, *model_keys]
    straight = EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'a'}"]))
    straight.run()
    EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'b'}", "steps=1"])).run()
    resumed = EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'b'}"]))
    resumed.run()
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)

    def train_rows(run):  # without the last column, images per second
        rows = (tmp_path / run / "losses.csv").read_text().splitlines()
        return [row.rsplit(",", 1)[0] for row in rows if ",train," in row]

    assert train_rows("a") == train_rows("b") and len(train_rows("a")) == 3
    assert [p.name for p in (tmp_path / "a" / "images").iterdir()] == ["step_00000003.png"]
    assert (tmp_path / "a" / "checkpoints" / "best.pt").is_file()
    saved = json.loads((tmp_path / "a" / "config.json").read_text())
    assert saved["train"]["model"] == kind and saved["model"]["image_size"] == SIZE
    with pytest.raises(ConfigError, match=r"holds a run with different settings \(lr\)"):
        EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'b'}", "lr=1e-3"])).run()
    with pytest.raises(
        ConfigError, match=rf"holds {SIZE}x{SIZE} images; the {kind} config has image_size=128"
    ):
        EncoderTrainer(*build_encoder_config(None, [f"model={kind}", f"dataset={pixels.root}"]))


def test_a_sigterm_saves_the_encoder_update_it_stopped_after_and_the_run_resumes_exactly(pixels, tmp_path):
    """A DLP run of hours stopped at a session's end keeps every update, not only those up to the last
    periodic checkpoint (here never: checkpoint_every is past the run)."""
    model_keys = [
        f"vqvae.{k}={','.join(map(str, v)) if isinstance(v, list) else v}" for k, v in TINY["vqvae"].items()
    ]
    base = ["model=vqvae", f"dataset={pixels.root}", *TINY_TRAIN, *model_keys, "checkpoint_every=100"]
    straight = EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'a'}"]))
    straight.run()
    stopped = EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'b'}"]))
    update = stopped.update

    def update_then_get_a_sigterm(batch):
        terms = update(batch)
        if stopped.step == 1:  # the second update: the signal arrives while it runs
            os.kill(os.getpid(), signal.SIGTERM)
        return terms

    stopped.update = update_then_get_a_sigterm
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        stopped.run()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone after the run
    assert torch.load(tmp_path / "b" / "checkpoints" / "latest.pt", weights_only=False)["step"] == 2
    assert (tmp_path / "b" / "images" / "step_00000002.png").is_file()
    resumed = EncoderTrainer(*build_encoder_config(None, [*base, f"out={tmp_path / 'b'}"]))
    resumed.run()
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
@pytest.mark.parametrize("encoder, agent", [("vqvae", "hiql"), pytest.param("dlp", "ec-sgiql", marks=NO_DLP)])
def test_pipeline_end_to_end(encoder, agent, tmp_path):
    from hecrl_agents.pipeline import PipelineConfig, run

    config = PipelineConfig(
        out=str(tmp_path / "pipe"),
        episodes=2,
        episode_length=12,
        image_size=SIZE,
        workers=1,
        encoder=encoder,
        encoder_steps=2,
        particles=4,
        agent=agent,
        agent_steps=2,
        agent_batch_size=8,
        eval_episodes=1,
        eval_max_steps=4,
    )
    summary = run(config)
    assert summary["eval_from_pixels"]["steps"] == 4
    assert (tmp_path / "pipe" / "agent" / "eval" / "step_2" / "episode_000.mp4").is_file()
    assert json.loads((tmp_path / "pipe" / "summary.json").read_text())["latent"] == summary["latent"]


def test_pixel_evaluation_encodes_every_live_env_in_one_call(latents, tmp_path, monkeypatch):
    from hecrl_agents.config import EvalConfig
    from hecrl_agents.diffusion import DiffuserConfig
    from hecrl_agents.ec_agents import ECSGIQL, SGIQLConfig
    from hecrl_agents.eit import EITConfig
    from hecrl_agents.evaluate import evaluate
    from hecrl_agents.iql import HIQL, IQLConfig

    kind, _, dataset = latents
    shape = tuple(dataset.keys()["observations/observation"]["shape"])
    normalizer = ObsNormalizer(np.zeros(shape[-1]), np.ones(shape[-1]))
    if kind == "dlp":  # agents with subgoals, so that the videos show the decoded one
        small = {"embed_dim": 16, "heads": 2, "hidden_dim": 16}
        sgiql = SGIQLConfig(diffuser=DiffuserConfig(layers=1, **small), num_samples=4, subgoal_interval=2)
        agent = ECSGIQL(shape, 5, normalizer, eit=EITConfig(views=2, **small), sgiql=sgiql)
    else:
        agent = HIQL(shape, 5, normalizer, IQLConfig(hidden_dim=16, num_layers=1, subgoal_steps=2))
    calls = []
    original = FrozenEncoder.encode_observation
    monkeypatch.setattr(
        FrozenEncoder, "encode_observation", lambda self, v: calls.append(len(v)) or original(self, v)
    )
    runs = {}
    for num_envs in (1, 2):
        calls.clear()
        config = EvalConfig(episodes=3, max_steps=3, videos=1, num_envs=num_envs)
        evaluate(
            agent,
            dataset.env_id,
            dataset.env_kwargs,
            config,
            tmp_path / str(num_envs),
            dataset.metadata["encoder"],
        )
        runs[num_envs] = json.loads((tmp_path / str(num_envs) / "metrics.json").read_text())["episodes"]
    # 2 envs: steps 0-2 of episodes 0 and 1, then of episode 2; goals join the first call of each episode
    assert calls == [2 + 2, 2, 2, 1 + 1, 1, 1]
    assert runs[1] == runs[2]
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "2" / "episode_000.mp4")
    assert frames.shape == (4, 384, 3 * 384 + 2 * 4, 3)  # camera | decoded subgoal | goal
