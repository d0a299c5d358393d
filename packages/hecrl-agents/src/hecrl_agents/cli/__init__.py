"""hecrl-agents' command-line layer: ``hecrl-train`` (and its ``encoder``, ``encode`` and ``pipeline``
subcommands), ``hecrl-eval``, ``hecrl-sweep`` and ``hecrl-report``.

Each command parses one config dataclass with tyro (the convention of ``hecrl_data.cli.command``) and
calls the library (``hecrl_agents.train``, ``evaluate``, ``encoders``, ``pipeline``, ``experiments``);
nothing below this package parses argv or imports it.
"""
