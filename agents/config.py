"""Validated settings: every config of the project is a frozen pydantic dataclass.

Declare a config with :func:`settings`; its fields carry their types (``Literal`` for
choices), their constraints (``Annotated[int, Field(ge=1)]``) and a docstring under each
field, which becomes the field's description and the help of its command-line flag::

    @settings
    class SweepConfig:
        seeds: Annotated[int, Field(ge=1)] = 5
        \"\"\"Teams per holdout.\"\"\"

Checks that involve several fields go in a ``@model_validator(mode="after")``.
Constructing a config in code raises pydantic's ``ValidationError`` on bad values (a bug
there shows its traceback); values that come from a user go through :func:`build`,
which raises one :class:`~agents.errors.ConfigError` sentence instead.
:func:`add_flags` and :func:`from_args` turn a config's fields into ``argparse`` flags;
:func:`parse_options` reads ``KEY=VALUE`` overrides.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TypeVar, dataclass_transform

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass as pydantic_dataclass
from pydantic.fields import FieldInfo

from agents.errors import ConfigError

C = TypeVar("C")

SETTINGS = ConfigDict(extra="forbid", use_attribute_docstrings=True, validate_default=True)
"""Unknown fields are refused; each field's docstring is its description."""


@dataclass_transform(frozen_default=True, field_specifiers=(Field, dataclasses.field))
def settings(cls: type[C]) -> type[C]:
    """Make ``cls`` a frozen, validated dataclass (see the module docstring)."""
    return pydantic_dataclass(frozen=True, config=SETTINGS)(cls)  # type: ignore[return-value]


def sentence(error: ValidationError, where: str = "") -> str:
    """A pydantic error as one sentence: ``"seeds must be >= 1: input should be ..."``."""
    parts = []
    for item in error.errors():
        field = ".".join(str(part) for part in item["loc"]) or where
        message = item["msg"]
        message = message[:1].lower() + message[1:]
        if message.startswith("value error, "):
            message = message[len("value error, ") :]
        shown = f"{field}: {message}" if field else message
        if "input" in item and item["type"] not in ("missing", "value_error"):
            shown += f" (got {item['input']!r})"
        parts.append(shown)
    return "; ".join(parts)


def build(cls: Callable[..., C], **values: Any) -> C:
    """``cls(**values)`` with a bad value reported as one ConfigError sentence."""
    try:
        return cls(**values)
    except ValidationError as exc:
        raise ConfigError(sentence(exc)) from None


def replace(config: C, **changes: Any) -> C:
    """:func:`dataclasses.replace` for user-given changes (errors as ConfigError)."""
    return build(type(config), **{**dataclasses.asdict(config), **changes})  # type: ignore[call-overload]


def fields(cls: type) -> dict[str, FieldInfo]:
    """The pydantic description of each field of a :func:`settings` class."""
    return dict(cls.__pydantic_fields__)  # type: ignore[attr-defined]


def _is_optional(annotation: Any) -> tuple[bool, Any]:
    """(whether None is allowed, the annotation without None)."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(members) < len(typing.get_args(annotation)):
            inner = members[0] if len(members) == 1 else typing.Union[tuple(members)]  # noqa: UP007
            return True, inner
    return False, annotation


def _sequence_of(annotation: Any) -> Any | None:
    """The item type of ``tuple[X, ...]``, else None."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return None


def parse_value(cls: type, name: str, text: str) -> Any:
    """The text of one field's value as that field's type.

    ``none`` means None where the field allows it; a ``tuple[X, ...]`` field takes
    comma-separated items. Raises ConfigError naming the field.
    """
    info = fields(cls)[name]
    optional, annotation = _is_optional(info.annotation)
    if optional and text.strip().lower() in ("none", "null", ""):
        return None
    item = _sequence_of(annotation)
    raw: Any = [t.strip() for t in text.split(",") if t.strip()] if item is not None else text
    try:
        return TypeAdapter(info.annotation).validate_python(raw)  # type: ignore[arg-type]
    except ValidationError as exc:
        raise ConfigError(sentence(exc, name.replace("_", "-"))) from None


def parse_options(cls: type[C], options: Iterable[str], flag: str) -> dict[str, Any]:
    """``KEY=VALUE`` overrides of ``cls``'s fields (e.g. ``--direct steps=600``)."""
    known = fields(cls)
    out: dict[str, Any] = {}
    for option in options:
        key, sep, text = option.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in known:
            raise ConfigError(
                f"{flag} takes KEY=VALUE with KEY one of {', '.join(known)}; got {option!r}"
            )
        out[key] = parse_value(cls, key, text.strip())
    return out


def _choices(annotation: Any) -> list[Any] | None:
    _, inner = _is_optional(annotation)
    inner = _sequence_of(inner) or inner
    if typing.get_origin(inner) is typing.Literal:
        return list(typing.get_args(inner))
    return None


def add_flags(
    parser: argparse.ArgumentParser,
    cls: type,
    only: Sequence[str] | None = None,
    skip: Sequence[str] = (),
    defaults: Any = None,
) -> None:
    """One ``--field-name`` flag per field of ``cls`` (or of ``only``), help from its docstring.

    A flag that is not given stays None, so :func:`from_args` keeps the config's default.
    ``defaults``: an instance whose values the help shows (default: the class's own).
    """
    shown = defaults if defaults is not None else None
    for name, info in fields(cls).items():
        if (only is not None and name not in only) or name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        default = getattr(shown, name) if shown is not None else info.default
        if isinstance(default, tuple):
            default = ",".join(map(str, default))
        help_text = f"{_plain(info.description or '')} (default: {default})"
        optional, annotation = _is_optional(info.annotation)
        if annotation is bool and not optional:
            parser.add_argument(
                flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text
            )
            continue
        choices = _choices(info.annotation)
        metavar = "{" + ",".join(map(str, choices)) + "}" if choices else name.upper()
        if _sequence_of(annotation) is not None:
            metavar += ",..."  # a tuple field takes comma-separated items
        parser.add_argument(
            flag, dest=name, type=_flag_type(cls, name), default=None, metavar=metavar,
            help=help_text,
        )  # fmt: skip


def _plain(docstring: str) -> str:
    """A field docstring's first paragraph as one line of help (no reST markup)."""
    text = docstring.strip().split("\n\n")[0]
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text).replace("``", "")
    return " ".join(text.split()).replace("%", "%%")


def _flag_type(cls: type, name: str) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return parse_value(cls, name, text)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = name  # argparse names the flag's type in its error message
    return parse


def from_args(cls: type[C], args: argparse.Namespace, base: C | None = None, **more: Any) -> C:
    """``cls`` from the flags :func:`add_flags` made (unset flags keep ``base``'s values).

    ``more``: values that come from elsewhere (other flags, fixed by the command).
    """
    values = dataclasses.asdict(base) if base is not None else {}  # type: ignore[call-overload]
    for name in fields(cls):
        value = getattr(args, name, None)
        if value is not None:
            values[name] = value
    return build(cls, **{**values, **more})


def as_json(config: Any) -> dict[str, Any]:
    """A config as JSON-able values (tuples as lists, paths as strings)."""
    dumped: dict[str, Any] = TypeAdapter(type(config)).dump_python(config, mode="json")
    return dumped
