"""Command-line layer: each command parses one config dataclass with tyro and calls the library."""
