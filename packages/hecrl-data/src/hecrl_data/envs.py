"""Making environments from the IDs that datasets record, through the Gymnasium API only.

A dataset records a module-qualified ID (``module:ID``): ``gymnasium.make`` imports the module, which
registers the ID. A bare ID typed on the command line is qualified here: if it is already registered
its entry point names the module; otherwise the ``gymnasium.envs`` entry points of installed packages
(the pre-1.0 Gymnasium plugin convention, which environment packages such as hecrl-envs declare) are
loaded once and the lookup is retried.
"""

from __future__ import annotations

import importlib.metadata

import gymnasium as gym

PLUGIN_GROUP = "gymnasium.envs"


def _load_plugins() -> None:
    for entry_point in importlib.metadata.entry_points(group=PLUGIN_GROUP):
        entry_point.load()()


def qualified_env_id(env_id: str) -> str:
    """``module:ID`` for ``env_id`` (returned unchanged when it already names its module)."""
    if ":" in env_id:
        return env_id
    if env_id not in gym.registry:
        _load_plugins()
    if env_id not in gym.registry:
        raise gym.error.NameNotFound(
            f"environment {env_id!r} is not registered and no installed package registers it; "
            "install its package or pass it as 'module:ID' (the module whose import registers it)"
        )
    entry_point = gym.registry[env_id].entry_point
    if not isinstance(entry_point, str):
        raise ValueError(f"{env_id!r} is registered with a callable entry point; pass it as 'module:ID'")
    return f"{entry_point.split(':')[0].split('.')[0]}:{env_id}"


def make_env(env_id: str, **kwargs) -> gym.Env:
    """``gymnasium.make`` with a clear error when the ID's package is missing."""
    try:
        return gym.make(env_id, **kwargs)
    except (gym.error.NameNotFound, gym.error.NamespaceNotFound, ModuleNotFoundError) as error:
        raise gym.error.NameNotFound(
            f"cannot make environment {env_id!r} ({error}); is the package that registers it installed?"
        ) from error
