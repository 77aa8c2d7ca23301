"""Command-line flags generated from the object that takes their values.

A :class:`Flags` names fields of one source (a pydantic model, a dataclass, or a function's
keyword parameters); each becomes a flag ``--field-name`` whose type, choices and default come
from the source, so a default lives in one place. ``Flags.values`` turns the parsed flags back
into keyword arguments for that source.

Types: ``int``, ``float``, ``str``, ``Literal`` (choices), ``X | None``, ``bool`` (a switch:
``--name`` when the default is false, ``--no-name`` when it is true) and tuples or sequences of
numbers or strings, written comma-separated (``--warm-noise 0.01,0.5``).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

#: A field without a default (a required keyword of the source).
REQUIRED: Any = object()


@dataclass(frozen=True)
class _Field:
    name: str
    annotation: Any
    default: Any
    description: str | None


@dataclass(frozen=True)
class _Kind:
    """How a flag's text becomes the field's value."""

    scalar: type
    choices: tuple[Any, ...] | None = None
    #: ``None``: one value; ``-1``: any number of comma-separated values; ``n``: exactly n.
    length: int | None = None


def _fields(source: Any) -> dict[str, _Field]:
    """The fields of a pydantic model, a dataclass or a function, with their defaults."""
    if isinstance(source, type) and issubclass(source, BaseModel):
        return {
            name: _Field(
                name,
                info.annotation,
                REQUIRED if info.default is PydanticUndefined else info.default,
                info.description,
            )
            for name, info in source.model_fields.items()
        }
    hints = typing.get_type_hints(source)
    if dataclasses.is_dataclass(source):
        out = {}
        for f in dataclasses.fields(source):
            default = f.default if f.default is not dataclasses.MISSING else REQUIRED
            out[f.name] = _Field(f.name, hints[f.name], default, None)
        return out
    params = inspect.signature(source).parameters.values()
    return {
        p.name: _Field(p.name, hints[p.name], REQUIRED if p.default is p.empty else p.default, None)
        for p in params
        if p.name in hints
    }


def _kind(annotation: Any) -> _Kind:
    origin = typing.get_origin(annotation)
    if origin is Literal:
        choices = typing.get_args(annotation)
        return _Kind(type(choices[0]), choices)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise TypeError(f"a flag needs one type, got {annotation!r}")
        return _kind(rest[0])
    if origin in (tuple, list, Sequence):
        if not args:
            raise TypeError(f"a flag needs the element type of {annotation!r}")
        if (len(args) == 2 and args[1] is Ellipsis) or origin is not tuple:
            return _Kind(args[0], length=-1)
        if len(set(args)) != 1:
            raise TypeError(f"a flag's tuple needs one element type, got {annotation!r}")
        return _Kind(args[0], length=len(args))
    if origin is not None or not isinstance(annotation, type):
        raise TypeError(f"no flag for the type {annotation!r}")
    return _Kind(annotation)


def _text(value: Any) -> str:
    """A default as a user would type it."""
    if isinstance(value, tuple | list):
        return ",".join(str(v) for v in value)
    return str(value)


@dataclass(frozen=True)
class Flags:
    """Flags for ``names`` (space-separated), fields of ``source``.

    ``help``: each flag's help text (the field's description when left out); ``defaults``:
    this command's own default where it differs from the source's; ``unset``: fields whose flag
    defaults to ``None`` and is left out of :meth:`values` when not given, so whoever takes the
    values applies its own default (one that depends on other inputs; the help says which);
    ``flags``: a flag name other than ``--field-name``; ``required``: fields the command line
    must give; ``choices``: the values a field accepts where its type does not say.
    """

    source: Any
    names: str
    help: Mapping[str, str] = field(default_factory=dict)
    defaults: Mapping[str, Any] = field(default_factory=dict)
    unset: frozenset[str] = frozenset()
    flags: Mapping[str, str] = field(default_factory=dict)
    required: frozenset[str] = frozenset()
    choices: Mapping[str, Sequence[Any]] = field(default_factory=dict)

    def _spec(self) -> dict[str, _Field]:
        known = _fields(self.source)
        missing = [n for n in self.names.split() if n not in known]
        if missing:
            raise TypeError(f"{self.source!r} has no field {', '.join(missing)}")
        return {n: known[n] for n in self.names.split()}

    def flag(self, name: str) -> str:
        return self.flags.get(name, "--" + name.replace("_", "-"))

    def _metavar(self, name: str) -> str:
        return self.flag(name).lstrip("-").replace("-", "_").upper()

    def default(self, name: str) -> Any:
        """The value a field takes when its flag is not given."""
        if name in self.defaults:
            return self.defaults[name]
        return self._spec()[name].default

    def add_to(self, parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
        for name, spec in self._spec().items():
            kind = _kind(spec.annotation)
            default = self.default(name)
            text = self.help.get(name) or spec.description or ""
            if kind.scalar is bool and kind.length is None:
                flag = self.flags.get(name) or (
                    "--no-" + name.replace("_", "-") if default is True else self.flag(name)
                )
                action = "store_false" if default is True else "store_true"
                parser.add_argument(flag, dest=name, action=action, help=text or None)
                continue
            required = name in self.required or default is REQUIRED
            value = None if name in self.unset or default is REQUIRED else default
            shown = not required and name not in self.unset and default not in (REQUIRED, None)
            if shown:
                text = f"{text} (default {_text(default)})".strip()
            if kind.length is not None:
                parser.add_argument(
                    self.flag(name),
                    dest=name,
                    default=None if value is None else _text(value),
                    required=required,
                    metavar="LO,HI" if kind.length == 2 else self._metavar(name),
                    help=text or None,
                )
                continue
            parser.add_argument(
                self.flag(name),
                dest=name,
                metavar=None if kind.choices or name in self.choices else self._metavar(name),
                type=kind.scalar,
                default=value,
                required=required,
                choices=self.choices.get(name, kind.choices),
                help=text or None,
            )

    def values(self, args: argparse.Namespace) -> dict[str, Any]:
        """The parsed flags as keyword arguments of the source (an unset flag left out)."""
        out: dict[str, Any] = {}
        for name, spec in self._spec().items():
            value = getattr(args, name)
            if value is None and name in self.unset:
                continue
            kind = _kind(spec.annotation)
            if kind.length is not None and isinstance(value, str):
                value = self._sequence(name, value, kind)
            out[name] = value
        return out

    def _sequence(self, name: str, text: str, kind: _Kind) -> tuple[Any, ...]:
        flag = self.flag(name)
        if kind.length and kind.length > 0:
            count = {2: "two"}.get(kind.length, str(kind.length))
            problem = f"{flag} must be {count} numbers LO,HI, got {text!r}"
        else:
            problem = f"{flag} must be a comma list of {kind.scalar.__name__}, got {text!r}"
        try:
            values = tuple(kind.scalar(p.strip()) for p in text.split(",") if p.strip())
        except ValueError:
            raise ValueError(problem) from None
        if kind.length and kind.length > 0 and len(values) != kind.length:
            raise ValueError(problem)
        return values


def arguments(*groups: Flags) -> Callable[[argparse.ArgumentParser], None]:
    """A function adding every group's flags to a parser."""

    def add(parser: argparse.ArgumentParser) -> None:
        for group in groups:
            group.add_to(parser)

    return add
