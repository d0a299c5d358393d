"""``hecrl-train pipeline``: pixels -> encoder -> latent dataset -> agent -> evaluation from pixels
(``hecrl_agents.pipeline``), at tiny sizes by default.

    hecrl-train pipeline --out runs/pipeline
    hecrl-train pipeline --out runs/pipeline-vq --encoder vqvae --agent gciql
"""

from __future__ import annotations

import json

from hecrl_agents.cli.common import ERRORS, fail, file_defaults
from hecrl_agents.malloc import tune_malloc
from hecrl_agents.pipeline import PipelineConfig, run
from hecrl_data.cli.command import parse


def main(command: str, argv: list[str]) -> None:
    """``hecrl-train pipeline ...`` (``command`` is "pipeline")."""
    try:
        config = parse(
            PipelineConfig,
            argv,
            prog=f"hecrl-train {command}",
            config_file=True,
            defaults=file_defaults(PipelineConfig),
        )
        tune_malloc()
        print(json.dumps(run(config), indent=2))
    except ERRORS as error:
        fail(error)
