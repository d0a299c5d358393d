"""``--config FILE.toml|json`` for tyro commands: the file's keys become flags placed before the user's.

So a file supplies defaults and the command line still wins (argparse keeps the last value given).
Keys are the config's field names (nested groups as tables or dotted keys: ``slurm.partition``).
"""

from __future__ import annotations

import json
from pathlib import Path

import tomllib


def _flags(mapping: dict, prefix: str = "") -> list[str]:
    out: list[str] = []
    for key, value in mapping.items():
        name = f"{prefix}{key}".replace("_", "-")
        if isinstance(value, dict):
            out += _flags(value, f"{prefix}{key}.")
        elif isinstance(value, bool):
            out.append(
                f"--{name}"
                if value
                else f"--{'.'.join(name.split('.')[:-1] + ['no-' + name.split('.')[-1]])}"
            )
        elif isinstance(value, list):
            out += [f"--{name}", *map(str, value)]
        elif value is not None:
            out += [f"--{name}", str(value)]
    return out


def expand_config_file(argv: list[str]) -> list[str]:
    """``argv`` with ``--config FILE`` replaced by the file's keys as flags (in front of the rest)."""
    rest, files = [], []
    items = iter(argv)
    for item in items:
        if item == "--config":
            path = next(items, None)
            if path is None:
                raise SystemExit("error: --config needs a file (a .toml or .json of this command's keys)")
            files.append(path)
        elif item.startswith("--config="):
            files.append(item.split("=", 1)[1])
        else:
            rest.append(item)
    prefix: list[str] = []
    for name in files:
        path = Path(name)
        if not path.is_file():
            raise SystemExit(f"error: --config {path} does not exist")
        if path.suffix == ".toml":
            mapping = tomllib.loads(path.read_text())
        elif path.suffix == ".json":
            mapping = json.loads(path.read_text())
        else:
            raise SystemExit(f"error: --config {path}: expected a .toml or .json file")
        prefix += _flags(mapping)
    # positional arguments first, so a file's list-valued flag cannot swallow them
    positional = (
        [a for a in rest if not a.startswith("-")][:1] if rest and not rest[0].startswith("-") else []
    )
    return positional + prefix + rest[len(positional) :]
