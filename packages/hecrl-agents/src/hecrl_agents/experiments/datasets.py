"""A recipe's dataset, made once and shared: collect (hecrl-data), or train an encoder and encode.

Every job that needs a recipe calls ``ensure_dataset``. It takes an exclusive file lock next to the
recipe's directory, so two jobs that want the same data at once (local processes, SLURM tasks on a
shared file system, Ray workers) make it once: the first collects (resuming an interrupted
collection), the others wait and then find ``recipe.json``, the marker written when every stage is
complete.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
from pathlib import Path

from hecrl_agents.experiments.resolve import (
    encoder_overrides,
    recipe_dir,
    recipe_env,
    recipe_fingerprint,
    recipe_obs_type,
)
from hecrl_agents.experiments.schema import CollectRecipe, EncodedRecipe, Experiment

MARKER = "recipe.json"


@contextlib.contextmanager
def file_lock(path: Path):
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the ``with`` block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def is_complete(root: Path, fingerprint: str) -> bool:
    marker = root / MARKER
    return marker.is_file() and json.loads(marker.read_text()).get("fingerprint") == fingerprint


def ensure_dataset(
    experiment: Experiment, name: str, datasets_dir: str | Path, threads: int = 1, device: str = "cpu"
) -> Path:
    """The root directory of recipe ``name``'s data, made first if it is not complete."""
    root = recipe_dir(experiment, name, datasets_dir)
    fingerprint = recipe_fingerprint(experiment, name)
    if is_complete(root, fingerprint):
        return root
    recipe = experiment.datasets[name]
    if isinstance(recipe, EncodedRecipe):  # the source first, under its own lock
        source = ensure_dataset(experiment, recipe.source, datasets_dir, threads, device)
    with file_lock(root.with_name(root.name + ".lock")):
        if is_complete(root, fingerprint):  # another job made it while we waited
            return root
        if isinstance(recipe, CollectRecipe):
            summary = _collect(experiment, recipe, root, threads)
        else:
            summary = _encode(recipe, source, root, device)
        marker = {
            "experiment": experiment.name,
            "recipe": name,
            "fingerprint": fingerprint,
            "settings": dataclasses.asdict(recipe),
            **summary,
        }
        (root / MARKER).write_text(json.dumps(marker, indent=2, default=str))
    return root


def _collect(experiment: Experiment, recipe: CollectRecipe, root: Path, threads: int) -> dict:
    from hecrl_data.collect import CollectConfig, collect

    config = CollectConfig(
        env=recipe_env(experiment, recipe),
        episodes=recipe.episodes,
        out=root,
        obs_type=recipe_obs_type(experiment, recipe),
        workers=recipe.workers or max(1, threads),
        seed=recipe.seed,
        val_fraction=recipe.val_fraction,
        episode_length=recipe.episode_length,
        resume=(root / "metadata.json").exists(),
        env_kwargs=dict(recipe.env_kwargs),
        policy_kwargs=dict(recipe.policy_kwargs),
    )
    dataset = collect(config)
    return {"transitions": dataset.metadata.get("transitions", {})}


def _encode(recipe: EncodedRecipe, source: Path, root: Path, device: str) -> dict:
    from hecrl_agents.encoders.config import build_encoder_config
    from hecrl_agents.encoders.latent_dataset import encode_dataset
    from hecrl_agents.encoders.training import EncoderTrainer

    run = root / "encoder"
    overrides = [*encoder_overrides(recipe), f"dataset={source}", f"out={run}", f"device={device}"]
    result = EncoderTrainer(*build_encoder_config(None, overrides)).run()
    best = run / "checkpoints" / "best.pt"
    checkpoint = best if best.is_file() else run / "checkpoints" / "latest.pt"
    latent = encode_dataset(
        checkpoint,
        source,
        root / "latent",
        device=device,
        precision=recipe.encode_precision,
        batch_size=recipe.encode_batch_size,
    )
    return {
        "transitions": latent.metadata.get("transitions", {}),
        "encoder": {
            "checkpoint": str(checkpoint),
            "steps": result["step"],
            "val_loss": result["best_val_loss"],
        },
        "reconstructions": str(run / "images"),
    }
