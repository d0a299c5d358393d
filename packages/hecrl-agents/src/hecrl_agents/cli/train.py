"""``hecrl-train``: train an agent on a hecrl-data dataset (``hecrl_agents.train.Trainer``).

    hecrl-train --preset ppp-cube-state/ec-sgiql --dataset data/ppp3 --out runs/ppp3-ecsgiql [--iql.alpha 0.2]
    hecrl-train --config run.toml [flags]      a file of dotted keys (iql.alpha = 0.2), under the flags
    hecrl-train ... --print-config             the resolved config, without running
    hecrl-train encoder|encode|pipeline ...    image encoders and the pixel pipeline (each has --help)

Order: the defaults, the preset, the config file, then the flags. Running the same command again
resumes the run in --out.
"""

from __future__ import annotations

import importlib
import json
import sys

from hecrl_agents.cli.common import ERRORS, fail
from hecrl_agents.config import PRESETS, ConfigError, TrainConfig, build_config, to_dict
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.train import Trainer
from hecrl_data.cli.command import parse

# subcommand -> module of hecrl_agents.cli with its main(argv); imported only when used
SUBCOMMANDS = {"encoder": "encoders", "encode": "encoders", "pipeline": "pipeline"}
DESCRIPTION = __doc__.split("\n\n", 1)[1].rstrip() + "\n\nPresets: " + ", ".join(PRESETS)


def _defaults(values: dict) -> TrainConfig:
    preset = values["--preset"]
    return build_config(values["--config"], [f"preset={preset}"] if preset else [])


def parse_train(argv: list[str] | None = None) -> TrainConfig:
    """The TrainConfig of a hecrl-train command line (``--print-config`` prints it and exits)."""
    return parse(
        TrainConfig,
        argv,
        prog="hecrl-train",
        description=DESCRIPTION,
        prescan_flags=("--preset",),
        config_file=True,
        defaults=_defaults,
        show=to_dict,
    )


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in SUBCOMMANDS:
        module = importlib.import_module(f"hecrl_agents.cli.{SUBCOMMANDS[argv[0]]}")
        module.main(argv[0], argv[1:])
        return
    try:
        config = parse_train(argv)
        if not config.dataset:
            raise ConfigError("no dataset: pass --dataset DIR (a directory made by hecrl-collect)")
        tune_malloc()  # reuse freed activation memory: faster on CPU (see hecrl_agents.malloc)
        trainer = Trainer(config)
        final = trainer.run()
    except ERRORS as error:
        fail(error)
    print(json.dumps({"final_eval": final, "run": str(trainer.out)}, indent=2))
    print(
        f"checkpoints in {trainer.out / 'checkpoints'}, metrics and videos in {trainer.out / 'eval'}, "
        f"TensorBoard logs in {trainer.out / 'tensorboard'}"
    )


if __name__ == "__main__":
    main()
