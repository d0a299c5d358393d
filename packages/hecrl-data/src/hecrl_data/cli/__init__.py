"""hecrl-data's command-line layer: ``hecrl-collect`` and ``hecrl-data``, which parse and call the library.

Nothing below this package parses argv; ``hecrl_data.cli.command`` holds the convention every hecrl
command follows (one tyro config dataclass, defaults from presets, files or checkpoints, ``--print-config``).
"""
