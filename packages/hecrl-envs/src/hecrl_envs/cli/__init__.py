"""hecrl-envs' command-line layer (``hecrl-envs-demo``): parses one config dataclass and calls the library."""
