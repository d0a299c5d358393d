"""``hecrl-envs-demo``: record the scripted collection policy of an env (``hecrl_envs.demo``).

    hecrl-envs-demo [--env-id HECRL/PPP-Cube-3-v0] [--seed 0] [--steps 200] [--out runs/demo]

hecrl-envs does not depend on hecrl-data, so this command spells the convention of
``hecrl_data.cli.command`` (one tyro config dataclass, ``--print-config``) itself.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from typing import Annotated

import tyro

from hecrl_envs.demo import DemoConfig, run


@dataclasses.dataclass
class DemoCommand:
    run: Annotated[DemoConfig, tyro.conf.arg(name="")]
    print_config: tyro.conf.FlagCreatePairsOff[bool] = False
    """Print the fully resolved config as JSON and exit without running."""


def main(argv: list[str] | None = None) -> None:
    command = tyro.cli(
        DemoCommand,
        args=argv,
        prog="hecrl-envs-demo",
        description=DemoConfig.__doc__,
        default=DemoCommand(run=DemoConfig()),
    )
    config = command.run
    if command.print_config:
        print(json.dumps(dataclasses.asdict(config), indent=2, default=str))
        return
    try:
        summary = run(config)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(summary, indent=2))
    print(f"wrote {config.out / 'rollout.mp4'}, {config.out / 'views.png'} and {config.out / 'summary.json'}")


if __name__ == "__main__":
    main()
