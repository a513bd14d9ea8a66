"""Turn a config dataclass into command-line options, so the dataclass stays the one
place where a training option, its type, its default and its help text are written.

The help text is each field's attribute docstring (the string under the field), read
by `docstring_parser` (the library tyro uses for the same job); the options are
typer's. A new field becomes a new option with no code here."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable
from typing import Annotated, Any, Literal, Optional

import docstring_parser
import typer

from sidechannel.config import TrainConfig
from sidechannel.problems.base import parse_params


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstring of each field of a dataclass, whitespace collapsed."""
    return {p.arg_name: " ".join((p.description or "").split()) for p in docstring_parser.parse_from_object(cls).params}


def _cli_type(hint: Any) -> Any:
    """A CLI-friendly annotation for a dataclass field type."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return hint  # typer makes it a choice
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        inner = [a for a in args if a is not type(None)]
        return Optional[_cli_type(inner[0])]
    if origin is tuple:
        return Optional[list[args[0]]]
    if origin is dict or hint is dict:
        return Optional[list[str]]
    return hint


def config_parameters(cls: type, *, skip: tuple[str, ...] = (), rename: dict[str, str] | None = None) -> list[inspect.Parameter]:
    """One keyword parameter with a typer.Option per field of `cls`."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    rename = rename or {}
    params = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        if isinstance(default, tuple) or f.default is dataclasses.MISSING:
            default = None
        flag = "--" + rename.get(f.name, f.name).replace("_", "-")
        annotation = Annotated[_cli_type(hints[f.name]), typer.Option(flag, help=docs.get(f.name, ""))]
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation))
    return params


def with_parameters(func: Callable, params: list[inspect.Parameter]) -> Callable:
    """Give `func(**kwargs)` the signature typer reads its options from."""
    # eval_str: under `from __future__ import annotations` the function's own annotations
    # are strings, and typer, handed the mixed signature, lost their help text.
    sig = inspect.signature(func, eval_str=True)
    own = [p for p in sig.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    func.__signature__ = sig.replace(parameters=own + params)
    func.__annotations__ = {p.name: p.annotation for p in own + params}
    return func


def given_fields(ctx: typer.Context, fields: dict) -> list[str]:
    """The names in `fields` whose values the user gave (not typer's defaults)."""
    return [name for name in fields if ctx.get_parameter_source(name).name != "DEFAULT"]


def override_parameters(skip: tuple[str, ...]) -> list[inspect.Parameter]:
    """TrainConfig's fields, less `skip`, as options that override an experiment's settings
    (a preset's budget, a study's defaults): none has a default, so only the ones given on
    the command line count (`given_overrides`)."""
    params = config_parameters(TrainConfig, skip=skip, rename={"problem_params": "param"})
    return [p.replace(default=None) for p in params]


def given_overrides(ctx: typer.Context, fields: dict, problem_id: str | None = None) -> dict:
    """The TrainConfig fields given on the command line, as TrainConfig values."""
    overrides = {name: fields[name] for name in given_fields(ctx, fields)}
    if "problem_params" in overrides:
        overrides["problem_params"] = parse_params(problem_id, overrides["problem_params"])
    if "error_levels" in overrides:
        overrides["error_levels"] = tuple(overrides["error_levels"])
    return overrides
