"""``hecrl-collect``: run an environment's scripted policy into a dataset directory (``hecrl_data.collect``).

hecrl-collect --env HECRL/PPP-Cube-3-v0 --episodes 7500 --out data/ppp3 --workers 2 [--resume]
"""

from __future__ import annotations

import json
import sys

from hecrl_data.cli.command import parse
from hecrl_data.collect import CollectConfig, collect
from hecrl_data.episode_file import DatasetError


def main(argv: list[str] | None = None) -> None:
    config = parse(CollectConfig, argv, prog="hecrl-collect")
    try:
        dataset = collect(config)
    except (DatasetError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({k: v for k, v in dataset.summary().items() if k != "keys"}, indent=2))


if __name__ == "__main__":
    main()
