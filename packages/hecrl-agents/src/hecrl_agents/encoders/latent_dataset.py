"""``hecrl-train encode``: write a latent dataset from a pixel dataset with a frozen encoder, once.

The latent dataset is an ordinary hecrl-data dataset: ``observations/observation`` and
``observations/goal`` hold latents, (views * K, 14) float32 particles for DLP (view 0 first) or flat
(views * D,) float32 vectors for the VQ-VAE; every other key (actions, achieved goals, infos, ...) is
copied unchanged. The metadata keeps the pixel dataset's ``env_id`` and ``env_kwargs`` (so the env made
from it is the pixel env, which hecrl-eval wraps with the encoder) and adds an ``encoder`` entry: the
checkpoint's absolute path and SHA-256, kind, config, particles per view, precision and memory layout,
and the source dataset.

Writing is episode by episode, each file atomic (as hecrl-collect), so an interrupted run keeps its
finished episodes and running the same command again encodes only the missing ones. Goal images, which
are constant within an episode, are encoded once per episode.
"""

from __future__ import annotations

import datetime
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hecrl_agents.encoders.base import EncoderError, FrozenEncoder, file_sha256, load_encoder, num_particles
from hecrl_data.dataset import SPLITS, Dataset, episode_path, write_metadata
from hecrl_data.episode_file import DatasetError, EpisodeFile, write_episode

IMAGE_KEYS = ("observations/observation", "observations/goal")


def _image_keys(dataset: Dataset) -> list[str]:
    keys = dataset.keys()
    obs = keys.get(IMAGE_KEYS[0])
    if obs is None or np.dtype(obs["dtype"]) != np.uint8 or len(obs["shape"]) != 4:
        found = None if obs is None else f"{obs['shape']} {obs['dtype']}"
        raise DatasetError(
            f"{dataset.root}: {IMAGE_KEYS[0]!r} is {found}; expected pixel frames (views, H, W, 3) uint8 "
            "(collect the dataset with obs_type=pixels)"
        )
    return [k for k in IMAGE_KEYS if k in keys]


def encoder_entry(path: Path, checkpoint: dict, encoder: FrozenEncoder, source: Dataset) -> dict:
    return {
        "checkpoint": str(path.resolve()),
        "sha256": file_sha256(path),
        "kind": checkpoint["kind"],
        "config": checkpoint["config"],
        "num_particles": num_particles(encoder.model),
        "step": checkpoint.get("step"),
        "trained_on": checkpoint.get("env_id"),
        **encoder.settings(),
        "source_dataset": str(source.root.resolve()),
    }


def encode_episode(encoder: FrozenEncoder, ep: EpisodeFile, keys: list[str]) -> dict[str, np.ndarray]:
    arrays = {}
    for key in ep.keys():
        if key not in keys:
            arrays[key] = ep.read(key)
            continue
        entry = ep._entry(key)
        if entry.get("constant"):  # e.g. the goal image: encode one frame, repeat it
            one = encoder.encode_observation(ep.read(key, 0, 1))
            arrays[key] = np.repeat(one, entry["shape"][0], axis=0)
        else:
            arrays[key] = encoder.encode_observation(ep.read(key))
    return arrays


def encode_dataset(
    checkpoint: str | Path,
    dataset: str | Path,
    out: str | Path,
    *,
    device: str = "cpu",
    precision: str = "auto",
    batch_size: int = 64,
    channels_last: bool | None = None,
    allow_other_env: bool = False,
) -> Dataset:
    """Encode every episode of the pixel dataset ``dataset`` into ``out`` (resuming if it exists)."""
    source = Dataset(dataset)
    keys = _image_keys(source)
    path = Path(checkpoint)
    model, saved = load_encoder(path, expect_env_id=None if allow_other_env else source.env_id)
    encoder = FrozenEncoder(model, device, precision, channels_last=channels_last, batch_size=batch_size)
    views, size = source.keys()[keys[0]]["shape"][:2]
    if size != encoder.image_size:
        raise EncoderError(
            f"{source.root} holds {size}x{size} images; "
            f"{path} encodes {encoder.image_size}x{encoder.image_size}"
        )
    entry = encoder_entry(path, saved, encoder, source)
    root = Path(out)
    if root.resolve() == source.root.resolve():
        raise EncoderError(f"out={root} is the pixel dataset itself; choose another directory")

    with source.open_episode(*_first_episode(source)) as ep:
        probe = {k: encoder.encode_observation(ep.read(k, 0, 1)) for k in keys}
    metadata = dict(source.metadata)
    metadata["keys"] = {
        k: {"shape": list(probe[k].shape[1:]), "dtype": probe[k].dtype.str} if k in probe else spec
        for k, spec in source.keys().items()
    }
    metadata["encoder"] = entry
    metadata = json.loads(json.dumps(metadata))
    if (root / "metadata.json").exists():
        existing = json.loads((root / "metadata.json").read_text())
        for field in ("sha256", "source_dataset", "precision", "channels_last"):
            if existing.get("encoder", {}).get(field) != entry[field]:
                raise EncoderError(
                    f"{root} holds latents made with encoder {field}="
                    f"{existing.get('encoder', {}).get(field)!r}; this run has {entry[field]!r}: "
                    "use the original settings to finish it, or a new --out"
                )
        metadata["created"] = existing.get("created")
    else:
        (root / "episodes").mkdir(parents=True, exist_ok=True)
        metadata["created"] = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    for stale in (root / "episodes").glob(".*.tmp"):
        stale.unlink()
    write_metadata(root, metadata)

    done = Dataset(root)
    todo = [(s, i) for s in SPLITS for i in source.episodes(s) if i not in set(done.episodes(s))]
    frames = sum(source.episode_length(i, s) + 1 for s, i in todo)
    bar = tqdm(total=frames * views, unit="image", unit_scale=True, desc=f"encoding ({entry['kind']})")
    started = time.perf_counter()
    for split, index in todo:
        with source.open_episode(index, split) as ep:
            arrays = encode_episode(encoder, ep, keys)
        write_episode(episode_path(root, split, index), arrays)
        bar.update(len(arrays[keys[0]]) * views)
    bar.close()
    metadata["encoding_seconds"] = round(
        metadata.get("encoding_seconds", 0) + time.perf_counter() - started, 1
    )
    write_metadata(root, metadata)
    return Dataset(root)


def _first_episode(dataset: Dataset) -> tuple[int, str]:
    for split in SPLITS:
        if dataset.episodes(split):
            return dataset.episodes(split)[0], split
    raise DatasetError(f"{dataset.root} has no complete episodes to encode")
