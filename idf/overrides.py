"""Dataclass configs from "name=value,name=value" text (environment variables, bench flags).

``replace_from_text(base, text)`` returns ``base`` with the named fields replaced
(``parse_fields(cls, text)``: the keyword arguments alone), each value
converted by the field's annotation: bool (true/false/1/0), int, float, str, ``X | None`` as X,
``tuple[str, ...]`` as "a+b". Unknown names, nested dataclass fields and values that do not
convert raise :class:`~idf.errors.ConfigError`; the dataclass's own checks run on the result.
"""

from __future__ import annotations

import dataclasses
import types
import typing

from idf.errors import ConfigError

T = typing.TypeVar("T")


def _convert(item: str, kind: object, value: str, what: str) -> object:
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        kind = next(a for a in args if a is not type(None))
    if typing.get_origin(kind) is tuple:
        return tuple(v for v in value.split("+") if v)
    if kind is bool:
        if value.lower() not in ("true", "false", "1", "0"):
            raise ConfigError(f"{what} {item!r}: expected true or false")
        return value.lower() in ("true", "1")
    for number, name in ((int, "an integer"), (float, "a number")):
        if kind is number:
            try:
                return number(value)
            except ValueError:
                raise ConfigError(f"{what} {item!r}: expected {name}") from None
    if kind is str:
        return value
    raise ConfigError(f"{what} {item!r}: this field cannot be set from text")


def parse_fields(cls: type, text: str, what: str = "override") -> dict:
    """The overrides in ``text`` as keyword arguments for the dataclass ``cls`` (see the module doc)."""
    hints = typing.get_type_hints(cls)
    names = sorted(f.name for f in dataclasses.fields(cls))
    kw: dict = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, sep, value = (s.strip() for s in item.partition("="))
        if not sep or name not in names:
            raise ConfigError(f"{what} {item!r}: expected name=value with name one of {names}")
        kw[name] = _convert(item, hints[name], value, what)
    return kw


def replace_from_text(base: T, text: str, what: str = "override") -> T:
    """``base`` (a dataclass instance) with the overrides in ``text``."""
    return dataclasses.replace(base, **parse_fields(type(base), text, what))
