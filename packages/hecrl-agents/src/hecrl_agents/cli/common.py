"""What hecrl-agents' commands share: the errors they report as one line, and defaults from a config file."""

from __future__ import annotations

import sys
from typing import NoReturn

from hecrl_agents.config import ConfigError, apply, read_file
from hecrl_agents.encoders.base import EncoderError
from hecrl_data.episode_file import DatasetError

# Bad input that a command reports as "error: ..." with exit status 2 (anything else is a bug: a traceback).
ERRORS = (ConfigError, DatasetError, EncoderError, FileNotFoundError, FloatingPointError)


def fail(error: Exception) -> NoReturn:
    print(f"error: {error}", file=sys.stderr)
    sys.exit(2)


def file_defaults(cls):
    """``parse(defaults=...)`` for a command whose only source of defaults is ``--config FILE``."""

    def defaults(values: dict):
        return apply(cls(), read_file(values["--config"])) if values["--config"] else None

    return defaults
