"""``hecrl-data``: inspect, validate and convert dataset directories.

hecrl-data info DIR                      summary, shapes, sizes
hecrl-data validate DIR                  check every episode; the first problem and its location
hecrl-data to-minari DIR DATASET_ID      write a Minari dataset (then minari.load_dataset(DATASET_ID))
hecrl-data from-minari DATASET_ID DIR    the inverse
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from hecrl_data.dataset import Dataset
from hecrl_data.episode_file import DatasetError


@dataclass
class Info:
    """Print a dataset's summary: env, collector, counts, bytes per transition, per-key shapes."""

    path: tyro.conf.Positional[Path]


@dataclass
class Validate:
    """Check every episode file (CRC, sizes, shapes); exit 1 if one is bad. Also reports missing episodes."""

    path: tyro.conf.Positional[Path]


@dataclass
class ToMinari:
    """Convert a split to a Minari dataset in Minari's dataset folder ($MINARI_DATASETS_PATH)."""

    path: tyro.conf.Positional[Path]
    dataset_id: tyro.conf.Positional[str]
    """Minari ID, namespace/name-vN, e.g. hecrl/ppp-cube-3-v0."""
    split: str = "train"
    """Which split to convert ('train' or 'val')."""


@dataclass
class FromMinari:
    """Convert a Minari dataset back into a dataset directory."""

    dataset_id: tyro.conf.Positional[str]
    path: tyro.conf.Positional[Path]


Command = (
    Annotated[Info, tyro.conf.subcommand("info")]
    | Annotated[Validate, tyro.conf.subcommand("validate")]
    | Annotated[ToMinari, tyro.conf.subcommand("to-minari")]
    | Annotated[FromMinari, tyro.conf.subcommand("from-minari")]
)


def run(command) -> int:
    if isinstance(command, Info):
        print(json.dumps(Dataset(command.path).summary(), indent=2))
    elif isinstance(command, Validate):
        dataset = Dataset(command.path)
        problems = dataset.validate()
        if problems:
            print(f"INVALID: {len(problems)} problem(s); the first: {problems[0]}", file=sys.stderr)
            for problem in problems[1:]:
                print(f"  also: {problem}", file=sys.stderr)
            return 1
        present = {s: len(dataset.episodes(s)) for s in ("train", "val")}
        print(f"OK: {command.path} ({present['train']} train and {present['val']} val episodes checked)")
        for split, missing in dataset.missing().items():
            if missing:
                print(
                    f"INCOMPLETE: split {split!r} lacks {len(missing)} of {dataset.requested(split)} "
                    f"requested episodes (first: {missing[0]}); `hecrl-collect ... --resume` collects them"
                )
    elif isinstance(command, ToMinari):
        from hecrl_data.minari_io import to_minari

        path = to_minari(Dataset(command.path), command.dataset_id, command.split)
        print(f"wrote Minari dataset {command.dataset_id!r} at {path}")
    elif isinstance(command, FromMinari):
        from hecrl_data.minari_io import from_minari

        dataset = from_minari(command.dataset_id, command.path)
        print(f"wrote {dataset.root} ({len(dataset)} episodes)")
    return 0


def main(argv: list[str] | None = None) -> None:
    command = tyro.cli(Command, args=argv)
    try:
        code = run(command)
    except DatasetError as error:
        print(f"error: {error}", file=sys.stderr)
        code = 2
    sys.exit(code)


if __name__ == "__main__":
    main()
