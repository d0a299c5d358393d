"""The command-line convention of every hecrl command, in one place (hecrl-agents' commands use it too).

A command parses ONE config dataclass with tyro: flags ``--key value``, nested groups ``--iql.alpha 0.2``,
booleans ``--resume`` / ``--no-resume``; ``--help`` lists every key with its docstring and default.

Defaults can come from what the command line names (a preset, a config file, a checkpoint). Those few
flags are read first (``prescan``), the defaults are built from them, and only then is the whole
command line parsed on top, so a flag the user gave always wins and a flag the user did not give never
overwrites a default from the preset, the file or the checkpoint. ``--help`` then shows those defaults.
``--print-config`` prints the resolved config as JSON (the form ``--config`` reads) and exits.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from collections.abc import Callable, Sequence
from typing import Annotated, TypeVar

import tyro

T = TypeVar("T")
CONFIG_HELP = "A .toml or .json file of config keys (dotted for groups: iql.alpha); applied before the flags."
PRINT_HELP = "Print the fully resolved config as JSON and exit without running."


def prescan(argv: Sequence[str], flags: Sequence[str]) -> dict[str, str | None]:
    """The values of ``flags`` (e.g. ``--preset``) in ``argv``, None where absent; everything else is
    left for the full parse."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    for flag in flags:
        parser.add_argument(flag, default=None)
    known, _ = parser.parse_known_args(list(argv))
    return {flag: getattr(known, flag.lstrip("-").replace("-", "_")) for flag in flags}


def parse(
    cls: type[T],
    argv: Sequence[str] | None = None,
    *,
    prog: str,
    description: str | None = None,
    prescan_flags: Sequence[str] = (),
    defaults: Callable[[dict[str, str | None]], T | None] | None = None,
    config_file: bool = False,
    show: Callable[[T], dict] | None = None,
) -> T:
    """Parse ``argv`` into a ``cls``, with defaults from ``defaults(prescanned flags)`` (None: the class's).

    ``config_file`` adds ``--config FILE`` (prescanned; ``defaults`` reads it). ``show`` turns the result
    into what ``--print-config`` prints (default: ``dataclasses.asdict``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    flags = [*prescan_flags, *(["--config"] if config_file else [])]
    values = prescan(argv, flags)
    default = defaults(values) if defaults is not None else None
    extra: list = []
    if config_file:
        extra.append(("config", Annotated[str | None, tyro.conf.arg(help=CONFIG_HELP, metavar="FILE")], None))
    flag = Annotated[bool, tyro.conf.FlagCreatePairsOff, tyro.conf.arg(help=PRINT_HELP)]
    extra.append(("print_config", flag, False))
    clash = {name for name, *_ in extra} & {f.name for f in dataclasses.fields(cls)}
    if clash:
        raise TypeError(f"{cls.__name__} has fields {sorted(clash)} that the convention's own flags use")
    command = dataclasses.make_dataclass(
        f"{cls.__name__}Command", [("run", Annotated[cls, tyro.conf.arg(name="")]), *extra]
    )
    description = description or cls.__doc__
    options = {} if default is None else {"default": command(run=default)}
    parsed = tyro.cli(command, args=argv, prog=prog, description=description, **options)
    if parsed.print_config:
        shown = show(parsed.run) if show is not None else dataclasses.asdict(parsed.run)
        print(json.dumps(shown, indent=2, default=str))
        raise SystemExit(0)
    return parsed.run


def only_keys(cls: type[T], keep: Sequence[str]) -> type[T]:
    """A subclass of the dataclass ``cls`` whose fields outside ``keep`` are hidden from the command line
    (they keep the default instance's values), e.g. the test-time keys of a training config."""
    hints = typing.get_type_hints(cls, include_extras=True)
    namespace: dict = {"__annotations__": {}, "__doc__": cls.__doc__}
    for f in dataclasses.fields(cls):
        if f.name in keep:
            continue
        namespace["__annotations__"][f.name] = Annotated[hints[f.name], tyro.conf.Suppress]
        if f.default_factory is not dataclasses.MISSING:
            namespace[f.name] = dataclasses.field(default_factory=f.default_factory)
        else:
            namespace[f.name] = dataclasses.field(default=f.default)
    return dataclasses.dataclass(type(cls.__name__, (cls,), namespace))


def positional(cls: type[T], names: Sequence[str], metavars: Sequence[str] = ()) -> type[T]:
    """A subclass of the dataclass ``cls`` whose fields ``names`` are positional arguments (in that order),
    so library configs need not carry tyro annotations."""
    hints = typing.get_type_hints(cls, include_extras=True)
    namespace: dict = {"__annotations__": {}, "__doc__": cls.__doc__}
    for name, metavar in zip(names, [*metavars, *[None] * len(names)], strict=False):
        kind = Annotated[hints[name], tyro.conf.Positional]
        named = Annotated[kind, tyro.conf.arg(metavar=metavar)] if metavar else kind
        namespace["__annotations__"][name] = named
    return dataclasses.dataclass(type(cls.__name__, (cls,), namespace))


def as_instance(cls: type[T], source) -> T:
    """``source`` (an instance of a base dataclass of ``cls``) as a ``cls`` with the same field values."""
    return cls(**{f.name: getattr(source, f.name) for f in dataclasses.fields(cls)})
