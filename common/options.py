"""Config fields that carry their own command-line help, so that `--help` and the config cannot drift.

Every command's options are the fields of its config dataclasses: a field declared with `option()`
states its default, its help text and how it is given on the command line, and `add_options` builds
the parser from the dataclass (for `cli.py` and the benchmarks alike; `parse_config` is the whole
command line of a module run as `python -m`). A field without a default is a required option. Types
come from the annotations: `Path`, `str`, `int`, `float`, `bool` (a `--flag/--no-flag` pair),
`X | None`, and `tuple[X, ...]` (given as `A B`, `A,B`, or the option again: `--x A --x B`).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path

from common.errors import UsageError


def option(default=dataclasses.MISSING, help: str = "", *, choices: tuple | None = None,
           positional: bool = False, must_exist: bool = False, metavar: str | None = None):
    """A dataclass field that is also a command-line option.

    `choices` limits the value (each item, for a tuple field); `positional` makes it an argument
    rather than a --flag; `must_exist` refuses a path that does not exist before any work starts.
    """
    metadata = {"help": help, "choices": choices, "positional": positional, "must_exist": must_exist,
                "metavar": metavar}
    return dataclasses.field(default=default, metadata=metadata)


def add_options(parser: argparse.ArgumentParser, cls) -> None:
    """One argument per field of the config dataclass `cls`, typed, defaulted and documented by it."""
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        if "help" not in field.metadata:
            raise TypeError(f"{cls.__name__}.{field.name} is not declared with option()")
        meta, hint = field.metadata, hints[field.name]
        required = field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING
        default = None if required else (field.default if field.default is not dataclasses.MISSING
                                         else field.default_factory())
        many = typing.get_origin(hint) is tuple
        kind = next(t for t in typing.get_args(hint) or (hint,) if t is not type(None))  # X of X | None
        convert = _existing_path if meta["must_exist"] else kind
        names = [field.name] if meta["positional"] else ["--" + field.name.replace("_", "-")]
        help_text = meta["help"]
        if not (default is None or default is False or many) and "default" not in help_text:
            help_text += " (default: %(default)s)"
        kwargs = {"help": help_text, "metavar": meta["metavar"]}
        if not meta["positional"]:
            kwargs["required"] = required
            kwargs["default"] = default
        if hint is bool:
            kwargs.pop("metavar")
            parser.add_argument(*names, action=argparse.BooleanOptionalAction, **kwargs)
        elif many:
            if default and "default" not in help_text:
                kwargs["help"] += f" (default: {','.join(map(str, default))})"
            parser.add_argument(*names, nargs="+", action=_Items, type=convert, choices=meta["choices"],
                                **kwargs)
        else:
            parser.add_argument(*names, type=convert, choices=meta["choices"], **kwargs)


def config_from_args(cls, args: argparse.Namespace):
    """The config dataclass `cls` filled from parsed arguments."""
    return cls(**{field.name: getattr(args, field.name) for field in dataclasses.fields(cls)})


def parse_config(cls, argv: list[str] | None, prog: str, description: str):
    """The config dataclass `cls` from the command line `argv` (default: sys.argv[1:]) of a module run
    as `python -m` (`prog`), whose `--help` prints `description` (its docstring) as it is written; a
    UsageError from the config's `__post_init__` exits as argparse's errors do."""
    parser = argparse.ArgumentParser(prog=prog, description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_options(parser, cls)
    args = parser.parse_args(argv)
    try:
        return config_from_args(cls, args)
    except UsageError as error:  # a config refusing its options: one line and status 2, as argparse's own
        parser.error(str(error))


class _Items(argparse.Action):
    """A tuple option given as `A B`, `A,B` or both: items are split at commas and each checked. Given
    again, it adds its items to those of the first time (`--run A --run B`), not to the default."""

    GIVEN = "_tuple_options_given"  # the namespace's record of the tuple options given so far

    def __init__(self, *args, type=str, choices=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.convert, self.allowed = type, choices

    def __call__(self, parser, namespace, values, option_string=None):
        given = vars(namespace).setdefault(self.GIVEN, set())
        items = list(getattr(namespace, self.dest)) if self.dest in given else []
        given.add(self.dest)
        for value in values:
            for item in (part.strip() for part in value.split(",")):
                if not item:
                    continue
                if self.allowed is not None and item not in self.allowed:
                    parser.error(f"argument {option_string or self.dest}: invalid choice: {item!r} "
                                 f"(choose from {', '.join(map(str, self.allowed))})")
                try:
                    items.append(self.convert(item))
                except (TypeError, ValueError, argparse.ArgumentTypeError) as error:
                    parser.error(f"argument {option_string or self.dest}: {error}")
        setattr(namespace, self.dest, tuple(items))


def _existing_path(text: str) -> Path:
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path} does not exist")
    return path
