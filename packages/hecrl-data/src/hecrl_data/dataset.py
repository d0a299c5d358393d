"""A dataset directory: ``metadata.json`` plus one file per complete episode.

::

    DIR/metadata.json             env ID and kwargs, collector and settings, seed, versions, splits, keys
    DIR/episodes/train-000000.zip one episode (see episode_file.py), written atomically
    DIR/episodes/val-000000.zip

An episode of T transitions holds T + 1 frames of every ``observations/...`` key (the observation
before each action, then the final one) and T values of ``actions``, ``rewards``, ``terminations``,
``truncations`` and ``infos/...``: the same layout as Minari episodes. The episodes present on disk
*are* the dataset: the metadata says what was asked for, and ``validate`` reports any gap.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np

from hecrl_data.envs import make_env
from hecrl_data.episode_file import FORMAT_VERSION, DatasetError, EpisodeFile, fsync_directory, write_episode

METADATA_FILE = "metadata.json"
EPISODE_DIR = "episodes"
SPLITS = ("train", "val")
_EPISODE_NAME = re.compile(r"^(train|val)-(\d{6})\.zip$")


def episode_path(root: Path, split: str, index: int) -> Path:
    return Path(root) / EPISODE_DIR / f"{split}-{index:06d}.zip"


def write_metadata(root: Path, metadata: dict) -> None:
    """Write ``metadata.json`` atomically (temporary file, fsync, rename)."""
    path = Path(root) / METADATA_FILE
    tmp = path.with_name(f".{METADATA_FILE}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(metadata, indent=2, sort_keys=True))
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_directory(path.parent)


def write_dataset(
    root: Path, episodes: Iterable[dict[str, np.ndarray]], metadata: dict, split: str = "train"
) -> Dataset:
    """A dataset directory from episode arrays (synthetic data, tests, conversions).

    Each episode (key -> array: T + 1 frames of every ``observations/...`` key, T of the others) is
    written atomically as episode 0, 1, ... of ``split``; then ``metadata`` (at least ``env_id``) plus the
    format, the keys' frame shapes and dtypes, and the episode and transition counts.
    """
    root = Path(root)
    (root / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
    keys, count, transitions = {}, 0, 0
    for index, arrays in enumerate(episodes):
        write_episode(episode_path(root, split, index), arrays)
        keys = {key: {"shape": list(v.shape[1:]), "dtype": v.dtype.str} for key, v in arrays.items()}
        count, transitions = index + 1, transitions + len(arrays["actions"])
    write_metadata(
        root,
        {
            "format": FORMAT_VERSION,
            **metadata,
            "keys": keys,
            "episodes": {split: count},
            "transitions": {split: transitions},
        },
    )
    return Dataset(root)


class Dataset:
    """Read access to a dataset directory (episodes, concatenated keys, the env it came from)."""

    def __init__(self, path: str | Path):
        self.root = Path(path)
        if not self.root.is_dir():
            raise DatasetError(f"dataset directory {self.root} does not exist")
        meta_path = self.root / METADATA_FILE
        if not meta_path.is_file():
            raise DatasetError(f"{self.root} is not a dataset: {METADATA_FILE} is missing")
        try:
            self.metadata = json.loads(meta_path.read_text())
        except json.JSONDecodeError as error:
            raise DatasetError(f"{meta_path} is not valid JSON ({error})") from error
        if self.metadata.get("format") != FORMAT_VERSION:
            raise DatasetError(
                f"{meta_path}: format {self.metadata.get('format')!r}; "
                f"this hecrl-data reads format {FORMAT_VERSION}"
            )
        self._present = self._scan()

    def _scan(self) -> dict[str, list[int]]:
        present: dict[str, list[int]] = {split: [] for split in SPLITS}
        folder = self.root / EPISODE_DIR
        if folder.is_dir():
            for name in os.listdir(folder):
                match = _EPISODE_NAME.match(name)
                if match:
                    present[match.group(1)].append(int(match.group(2)))
        return {split: sorted(indices) for split, indices in present.items()}

    # ----- what is there -----
    @property
    def env_id(self) -> str:
        """The module-qualified Gymnasium ID, e.g. ``hecrl_envs:HECRL/PPP-Cube-3-v0``."""
        return self.metadata["env_id"]

    @property
    def env_kwargs(self) -> dict:
        return dict(self.metadata.get("env_kwargs", {}))

    def episodes(self, split: str = "train") -> list[int]:
        """Indices of the complete episodes of ``split`` present on disk."""
        if split not in SPLITS:
            raise ValueError(f"split {split!r} is not one of {SPLITS}")
        return list(self._present[split])

    def requested(self, split: str = "train") -> int:
        return int(self.metadata.get("episodes", {}).get(split, 0))

    def keys(self) -> dict[str, dict]:
        """Per-frame ``shape``/``dtype`` of every stored key (from the metadata)."""
        return self.metadata.get("keys", {})

    def __len__(self) -> int:
        return len(self._present["train"])

    # ----- reading -----
    def open_episode(self, index: int, split: str = "train") -> EpisodeFile:
        path = episode_path(self.root, split, index)
        if not path.is_file():
            raise DatasetError(f"{path}: episode {index} of split {split!r} is not in the dataset")
        return EpisodeFile(path)

    def episode_length(self, index: int, split: str = "train") -> int:
        """Transitions in one episode (reads only the file's index)."""
        with self.open_episode(index, split) as ep:
            return ep.length("actions")

    def episode(self, index: int, split: str = "train") -> dict[str, np.ndarray]:
        """Every key of one episode, as arrays."""
        with self.open_episode(index, split) as ep:
            return ep.read_all()

    def iter_episodes(self, split: str = "train") -> Iterator[dict[str, np.ndarray]]:
        for index in self.episodes(split):
            yield self.episode(index, split)

    def load(self, keys: list[str], split: str = "train") -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Concatenate ``keys`` over the split's episodes; also returns each episode's transition count.

        The result is held in RAM (for larger data see ``hecrl_data.storage``). Each key's array is
        allocated once at its final size and filled episode by episode, so the peak is the result plus
        one episode, not twice the result.
        """
        indices = self.episodes(split)
        if not indices:
            raise DatasetError(f"{self.root}: split {split!r} has no complete episodes")
        lengths, rows, entries = [], {key: [] for key in keys}, {}
        for index in indices:  # first pass: sizes only (each file's index)
            with self.open_episode(index, split) as ep:
                lengths.append(ep.length("actions"))
                for key in keys:
                    entry = ep.entry(key)
                    first = entries.setdefault(key, entry)
                    if entry["shape"][1:] != first["shape"][1:] or entry["dtype"] != first["dtype"]:
                        raise DatasetError(
                            f"{ep.path}: key {key!r} has frames {entry['shape'][1:]} {entry['dtype']}, "
                            f"other episodes {first['shape'][1:]} {first['dtype']}"
                        )
                    rows[key].append(entry["shape"][0])
        arrays = {
            key: np.empty((sum(rows[key]), *entries[key]["shape"][1:]), dtype=np.dtype(entries[key]["dtype"]))
            for key in keys
        }
        starts = {key: 0 for key in keys}
        for position, index in enumerate(indices):  # second pass: the frames, into place
            with self.open_episode(index, split) as ep:
                for key in keys:
                    n = rows[key][position]
                    arrays[key][starts[key] : starts[key] + n] = ep.read(key)
                    starts[key] += n
        return arrays, np.array(lengths, dtype=np.int64)

    def fingerprint(self, split: str = "train") -> str:
        """Changes whenever the split's episode files or the metadata's keys change (names, sizes and
        modification times; nothing is read), e.g. after ``hecrl-collect --resume`` added episodes."""
        digest = hashlib.sha256(json.dumps([split, self.keys()], sort_keys=True).encode())
        for index in self.episodes(split):
            info = episode_path(self.root, split, index).stat()
            digest.update(f"{index}:{info.st_size}:{info.st_mtime_ns};".encode())
        return digest.hexdigest()

    def make_env(self, **overrides) -> gym.Env:
        """The environment the data came from (``gymnasium.make`` of the recorded ID and kwargs)."""
        return make_env(self.env_id, **{**self.env_kwargs, **overrides})

    def summary(self) -> dict:
        """Counts, sizes and shapes, for ``hecrl-data info``."""
        files = [episode_path(self.root, s, i) for s in SPLITS for i in self._present[s]]
        size = sum(f.stat().st_size for f in files)
        transitions = self.metadata.get("transitions", {})
        total = sum(int(v) for v in transitions.values()) if transitions else None
        return {
            "path": str(self.root),
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "collector": self.metadata.get("collector"),
            "seed": self.metadata.get("seed"),
            "episodes_present": {s: len(self._present[s]) for s in SPLITS},
            "episodes_requested": {s: self.requested(s) for s in SPLITS},
            "transitions": transitions,
            "bytes_on_disk": size,
            "bytes_per_transition": round(size / total, 1) if total else None,
            "keys": self.keys(),
        }

    def missing(self) -> dict[str, list[int]]:
        """Requested episodes not (yet) on disk, per split: what ``hecrl-collect --resume`` would collect."""
        return {s: sorted(set(range(self.requested(s))) - set(self._present[s])) for s in SPLITS}

    def validate(self) -> list[str]:
        """Check every episode file present; the problems found, each naming its file.

        Missing episodes (an interrupted collection) are not problems: see ``missing``.
        """
        problems = []
        if not self.keys() and any(self._present.values()):
            problems.append(
                f"{self.root / METADATA_FILE}: lists no keys although episodes exist "
                "(`hecrl-collect ... --resume` repairs it)"
            )
        for split in SPLITS:
            for index in self._present[split]:
                try:
                    with self.open_episode(index, split) as ep:
                        ep.verify()
                        _check_episode(ep, self.keys())
                except DatasetError as error:
                    problems.append(str(error))
        return problems


def _check_episode(ep: EpisodeFile, keys: dict[str, dict]) -> None:
    steps = ep.length("actions")
    for key, spec in keys.items():
        entry = ep.index.get(key)
        if entry is None:
            raise DatasetError(f"{ep.path}: key {key!r} is missing")
        expected = steps + 1 if key.startswith("observations") else steps
        if (
            entry["shape"][0] != expected
            or entry["shape"][1:] != spec["shape"]
            or entry["dtype"] != spec["dtype"]
        ):
            raise DatasetError(
                f"{ep.path}: key {key!r} has shape {entry['shape']} {entry['dtype']}, expected "
                f"[{expected}, *{spec['shape']}] {spec['dtype']}"
            )
