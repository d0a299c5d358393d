"""The image-based pipeline end to end, in one call (``hecrl-train pipeline``, in ``hecrl_agents.cli``).

    hecrl-train pipeline --out runs/pipeline                       # PPP-Cube-1, DLP + EC-IQL, tiny sizes
    hecrl-train pipeline --out runs/pipeline-vq --encoder vqvae --agent gciql

Stages, each written under ``out`` and skipped (or resumed) when a later run finds it done:

1. ``pixels/``: hecrl-collect of ``env`` with ``obs_type=pixels`` (two views per frame);
2. ``encoder/``: hecrl-train encoder (preset ``smoke/<encoder>``, ``encoder_steps`` updates);
3. ``latent/``: hecrl-train encode with the encoder's last checkpoint;
4. ``agent/``: hecrl-train of ``agent`` (preset ``ppp-cube-image/<agent>`` with small networks) on the
   latent dataset, evaluated at the end *from pixels*: the env renders images, the frozen encoder turns
   them into latents online, and the videos show the decoded subgoals (EC-SGIQL, HIQL).

The defaults run in a few minutes on 2 CPU cores (64 x 64 images, small models, few updates): a check
that every stage fits, not a result. ``summary.json`` lists the stage outputs and the final metrics.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from hecrl_agents.config import ConfigError


@dataclass
class PipelineConfig:
    """Collect pixels -> train an encoder -> encode -> train an agent -> evaluate from pixels."""

    out: str = "runs/pipeline"
    """Directory of every stage's output."""
    env: str = "HECRL/PPP-Cube-1-v0"
    """Environment ID (pixel observations)."""
    episodes: int = 12
    """Training episodes to collect (plus 10% validation episodes)."""
    episode_length: int = 100
    """Steps per collected episode."""
    image_size: int = 64
    """Rendered view side in pixels (the paper: 128)."""
    workers: int = 2
    """Collection worker processes."""
    encoder: str = "dlp"
    """dlp (particles, for the entity-centric agents) or vqvae (flat latents, for gciql / hiql)."""
    encoder_steps: int = 100
    """Encoder training updates."""
    particles: int = 10
    """DLP: particles per view (the paper: 20 at 128 x 128)."""
    agent: str = "ec-iql"
    """ec-iql or ec-sgiql on DLP latents; gciql or hiql on VQ-VAE latents."""
    agent_steps: int = 300
    """Agent training updates."""
    agent_batch_size: int = 64
    """Agent batch size (at most the dataset's transitions)."""
    eval_episodes: int = 2
    """Evaluation episodes (from pixels)."""
    eval_max_steps: int = 100
    """Steps per evaluation episode."""
    device: str = "cpu"
    """cpu or cuda, for every stage."""
    seed: int = 0
    """Seeds collection, encoder and agent."""


ENTITY = ("ec-iql", "ec-sgiql")
FLAT = ("gciql", "hiql")


def _check(config: PipelineConfig) -> None:
    if config.encoder not in ("dlp", "vqvae"):
        raise ConfigError(f"encoder={config.encoder!r} is not one of ('dlp', 'vqvae')")
    wanted = ENTITY if config.encoder == "dlp" else FLAT
    if config.agent not in wanted:
        raise ConfigError(
            f"agent={config.agent!r} does not train on {config.encoder} latents; choose one of {wanted}"
        )


def collect_pixels(config: PipelineConfig, root: Path):
    from hecrl_data.collect import CollectConfig, collect
    from hecrl_data.dataset import Dataset

    out = root / "pixels"
    if (out / "metadata.json").exists() and not any(Dataset(out).missing().values()):
        return Dataset(out)
    return collect(
        CollectConfig(
            env=config.env,
            episodes=config.episodes,
            out=out,
            obs_type="pixels",
            workers=config.workers,
            seed=config.seed,
            episode_length=config.episode_length,
            resume=(out / "metadata.json").exists(),
            env_kwargs={"image_size": config.image_size},
        )
    )


def train_encoder(config: PipelineConfig, root: Path, pixels) -> Path:
    from hecrl_agents.encoders.config import build_encoder_config
    from hecrl_agents.encoders.training import EncoderTrainer

    kind = config.encoder
    keys = {
        "preset": f"smoke/{kind}",
        "dataset": str(pixels.root),
        "out": str(root / "encoder"),
        "steps": config.encoder_steps,
        "device": config.device,
        "seed": config.seed,
        f"{kind}.image_size": config.image_size,
    }
    if kind == "dlp":
        keys["dlp.num_particles"] = config.particles
        keys["dlp.glimpse_size"] = max(8, config.image_size // 4)
    EncoderTrainer(*build_encoder_config(base=keys)).run()
    return root / "encoder" / "checkpoints" / "latest.pt"


def train_agent(config: PipelineConfig, root: Path, latent) -> dict:
    from hecrl_agents.config import build_config
    from hecrl_agents.train import Trainer

    keys = {
        "preset": f"ppp-cube-image/{config.agent}",
        "dataset": str(latent.root),
        "out": str(root / "agent"),
        "steps": config.agent_steps,
        "eval_every": config.agent_steps,
        "log_every": max(1, config.agent_steps // 10),
        "batch_size": config.agent_batch_size,
        "iql.hidden_dim": 128,
        "iql.num_layers": 2,
        "eval.episodes": config.eval_episodes,
        "eval.max_steps": config.eval_max_steps,
        "eval.videos": 1,
        "device": config.device,
        "seed": config.seed,
        "subgoal_steps": 10,
    }
    if config.agent in ENTITY:
        keys.update({"eit.hidden_dim": 64, "eit.embed_dim": 32, "eit.heads": 4})
    if config.agent == "ec-sgiql":
        keys.update({"sgiql.num_samples": 16, "sgiql.diffuser.layers": 2, "sgiql.subgoal_interval": 10})
    trainer = Trainer(build_config(base=keys))
    return trainer.run()


def run(config: PipelineConfig) -> dict:
    from hecrl_agents.encoders.latent_dataset import encode_dataset

    _check(config)
    root = Path(config.out)
    root.mkdir(parents=True, exist_ok=True)
    times = {}
    t = time.perf_counter()
    pixels = collect_pixels(config, root)
    times["collect_s"] = time.perf_counter() - t
    t = time.perf_counter()
    checkpoint = train_encoder(config, root, pixels)
    times["encoder_s"] = time.perf_counter() - t
    t = time.perf_counter()
    latent = encode_dataset(checkpoint, pixels.root, root / "latent", device=config.device)
    times["encode_s"] = time.perf_counter() - t
    t = time.perf_counter()
    metrics = train_agent(config, root, latent)
    times["agent_s"] = time.perf_counter() - t
    agent_checkpoint = root / "agent" / "checkpoints" / "latest.pt"
    summary = {
        "config": asdict(config),
        "pixels": str(pixels.root),
        "encoder_checkpoint": str(checkpoint),
        "reconstructions": str(root / "encoder" / "images"),
        "latent": str(latent.root),
        "agent_checkpoint": str(agent_checkpoint),
        "eval_from_pixels": metrics,
        "videos": str(root / "agent" / "eval"),
        "seconds": {k: round(v, 1) for k, v in times.items()},
        "evaluate_again": f"hecrl-eval --checkpoint {agent_checkpoint} --eval.episodes 10",
    }
    (root / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
