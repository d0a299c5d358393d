"""Lossless conversion between our datasets and Minari's (``hecrl-data to-minari`` / ``from-minari``).

Minari keeps T + 1 infos per episode (the reset info first); ours keeps the T step infos, so the export
puts a copy of the first step's infos in front and the import drops it. Our metadata travels beside
the Minari dataset as ``hecrl_metadata.json``. Images are stored uncompressed by Minari (no JPEG), so
the round trip is exact, array for array.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from hecrl_data.dataset import Dataset, episode_path, write_metadata
from hecrl_data.episode_file import DatasetError, write_episode

SIDECAR = "hecrl_metadata.json"
_BATCH = 16  # episodes per Minari write, so a pixel dataset is never held whole in memory


def _nest(arrays: dict[str, np.ndarray], prefix: str):
    """``{"observations/a": x, "observations/b/c": y}`` -> ``{"a": x, "b": {"c": y}}`` (or the bare array)."""
    if prefix in arrays:
        return arrays[prefix]
    nested: dict = {}
    for key, value in arrays.items():
        if not key.startswith(prefix + "/"):
            continue
        node = nested
        *parents, leaf = key[len(prefix) + 1 :].split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def _flat(value, prefix: str) -> dict[str, np.ndarray]:
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            out.update(_flat(item, f"{prefix}/{key}"))
        return out
    return {prefix: np.asarray(value)}


def _buffer(index: int, arrays: dict[str, np.ndarray]):
    from minari.data_collector import EpisodeBuffer

    infos = {
        key.split("/", 1)[1]: np.concatenate([arrays[key][:1], arrays[key]])
        for key in arrays
        if key.startswith("infos/")
    }
    return EpisodeBuffer(
        id=index,
        observations=_nest(arrays, "observations"),
        actions=arrays["actions"],
        rewards=list(arrays["rewards"]),
        terminations=list(arrays["terminations"]),
        truncations=list(arrays["truncations"]),
        infos=infos,
    )


def to_minari(dataset: Dataset, dataset_id: str, split: str = "train") -> Path:
    """Write ``split`` of ``dataset`` as the Minari dataset ``dataset_id``; returns its directory."""
    import minari
    from minari.storage import get_dataset_path

    indices = dataset.episodes(split)
    if not indices:
        raise DatasetError(f"{dataset.root}: split {split!r} has no episodes to convert")
    env = dataset.make_env()
    minari_dataset = None
    for start in range(0, len(indices), _BATCH):
        buffers = [
            _buffer(k, dataset.episode(i, split))
            for k, i in enumerate(indices[start : start + _BATCH], start)
        ]
        if minari_dataset is None:
            with warnings.catch_warnings():  # Minari's advice to name an author and a code link
                warnings.filterwarnings(
                    "ignore", message=r"`(author|author_email|code_permalink)` is set to None"
                )
                minari_dataset = _create(minari, dataset_id, buffers, env, dataset, split)
        else:
            minari_dataset.update_dataset_from_buffer(buffers)
    env.close()
    path = get_dataset_path(dataset_id)
    sidecar = {**dataset.metadata, "minari_split": split, "minari_episode_indices": indices}
    (path / SIDECAR).write_text(json.dumps(sidecar, indent=2, sort_keys=True))
    return path


def _create(minari, dataset_id, buffers, env, dataset: Dataset, split: str):
    return minari.create_dataset_from_buffers(
        dataset_id,
        buffers,
        env=env,
        eval_env=env.spec,
        observation_space=env.observation_space,
        action_space=env.action_space,
        algorithm_name=(dataset.metadata.get("collector") or {}).get("name"),
        description=f"Converted by hecrl-data from {dataset.root} (split {split!r}).",
        jpeg_encoding=False,
    )


def from_minari(dataset_id: str, out: Path) -> Dataset:
    """Write the Minari dataset ``dataset_id`` as a hecrl-data dataset in ``out``."""
    import minari
    from minari.storage import get_dataset_path

    out = Path(out)
    if (out / "metadata.json").exists():
        raise DatasetError(f"{out} already holds a dataset; choose a new directory")
    source = minari.load_dataset(dataset_id)
    sidecar_path = get_dataset_path(dataset_id) / SIDECAR
    metadata = (
        json.loads(sidecar_path.read_text())
        if sidecar_path.is_file()
        else {
            "format": 1,
            "env_id": source.spec.env_spec.id if source.spec.env_spec else None,
            "env_kwargs": dict(source.spec.env_spec.kwargs) if source.spec.env_spec else {},
            "collector": {"name": source.spec.algorithm_name, "settings": {}},
        }
    )
    split = metadata.pop("minari_split", "train")
    indices = metadata.pop("minari_episode_indices", None)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    keys, transitions = {}, 0
    for k, episode in enumerate(source.iterate_episodes()):
        arrays = _flat(episode.observations, "observations")
        arrays["actions"] = np.asarray(episode.actions)
        arrays["rewards"] = np.asarray(episode.rewards, dtype=np.float32)
        arrays["terminations"] = np.asarray(episode.terminations, dtype=bool)
        arrays["truncations"] = np.asarray(episode.truncations, dtype=bool)
        for name, value in (episode.infos or {}).items():
            arrays.update({key: v[1:] for key, v in _flat(value, f"infos/{name}").items()})
        write_episode(episode_path(out, split, indices[k] if indices else k), arrays)
        keys = {key: {"shape": list(v.shape[1:]), "dtype": v.dtype.str} for key, v in arrays.items()}
        transitions += len(arrays["actions"])
    # Only this split came through Minari: describe it, and nothing the export did not carry.
    metadata.update(keys=keys, transitions={split: transitions}, episodes={split: source.total_episodes})
    if indices:
        metadata["episodes"] = {split: max(indices) + 1}  # sparse indices: the gaps show as missing
    write_metadata(out, metadata)
    return Dataset(out)
