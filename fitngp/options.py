"""Typed, validated configuration objects built from YAML.

Every component's config is a frozen dataclass whose fields are declared with :func:`option`,
which carries the field's documentation and its allowed range. :func:`build` turns a parsed
YAML mapping into such a dataclass and stops at the first mistake with ONE
:class:`ConfigError` that names the file, the line, the key and what is allowed.

This module imports only the standard library and PyYAML, so the CLI's ``--help`` path stays
fast.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import yaml

__all__ = ["ConfigError", "option", "build", "describe", "load_yaml", "YamlDoc", "merge", "with_overrides"]


class ConfigError(ValueError):
    """A configuration file is wrong. The message names the file, the line, the key and the fix."""

    def __init__(self, file: str | Path | None, line: int | None, key: str, message: str):
        self.file = str(file) if file is not None else "<config>"
        self.line = line
        self.key = key
        self.reason = message
        where = self.file if line is None else f"{self.file}:{line}"
        super().__init__(f"{where}: {key}: {message}")


def option(default: Any = MISSING, doc: str = "", *, ge: float | None = None, le: float | None = None,
           gt: float | None = None, lt: float | None = None, choices: typing.Sequence[Any] | None = None,
           default_factory: Any = MISSING) -> Any:
    """A config field with its documentation and its allowed values.

    ``ge``/``le``/``gt``/``lt`` bound numbers (and every element of a numeric list);
    ``choices`` restricts to a set of values.
    """
    meta = {"doc": doc, "ge": ge, "le": le, "gt": gt, "lt": lt, "choices": tuple(choices) if choices else None}
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if isinstance(default, (list, dict)):
        value = default
        return dataclasses.field(default_factory=lambda: typing.cast(Any, value).copy(), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


# ---------------------------------------------------------------------------------------------
# YAML with line numbers


@dataclass
class YamlDoc:
    """A parsed YAML mapping with the line of every key (1-based), for error messages."""

    file: str
    data: Any
    lines: dict[tuple[str, ...], int]

    def line(self, path: tuple[str, ...]) -> int | None:
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return None


def _node_lines(node: yaml.Node, prefix: tuple[str, ...], out: dict[tuple[str, ...], int],
                file: str | Path | None = None) -> None:
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = (*prefix, str(key_node.value))
            if key in out and str(key_node.value) != "<<":
                raise ConfigError(file, key_node.start_mark.line + 1, ".".join(key),
                                  f"duplicate key (first set on line {out[key]}); keep one of them")
            out[key] = key_node.start_mark.line + 1
            _node_lines(value_node, key, out, file)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            key = (*prefix, str(i))
            out[key] = item.start_mark.line + 1
            _node_lines(item, key, out, file)


def load_yaml(path: str | Path) -> YamlDoc:
    """Read a YAML mapping from ``path`` with key line numbers; raise ConfigError if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, None, "(file)", "no such file; pass an existing YAML file with --config")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        line = path.read_bytes()[:e.start].count(b"\n") + 1
        raise ConfigError(path, line, "(encoding)", f"not UTF-8 text (byte 0x{e.object[e.start]:02x}); "
                          "save the file as UTF-8") from None
    except OSError as e:
        raise ConfigError(path, None, "(file)", f"cannot read it: {e.strerror}") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(e, "problem", None) or str(e)
        raise ConfigError(path, line, "(syntax)", f"not valid YAML: {problem}") from None
    lines: dict[tuple[str, ...], int] = {}
    if node is not None:
        _node_lines(node, (), lines, path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path, 1, "(top level)", "the file must hold a mapping of sections (key: value)")
    return YamlDoc(str(path), data, lines)


# ---------------------------------------------------------------------------------------------
# building dataclasses


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        args = get_args(tp)
        inner = _type_name(args[0]) if args else "any"
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} × {inner}"
        return f"a list of {inner}"
    if origin is dict:
        return "a mapping"
    if tp is type(None):
        return "null"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


class _Ctx:
    def __init__(self, doc: YamlDoc | None):
        self.doc = doc

    def fail(self, path: tuple[str, ...], message: str) -> typing.NoReturn:
        file = self.doc.file if self.doc else None
        line = self.doc.line(path) if self.doc else None
        raise ConfigError(file, line, ".".join(path) or "(top level)", message)


def _convert(value: Any, tp: Any, path: tuple[str, ...], ctx: _Ctx, meta: dict | None) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, path, ctx, meta)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        ctx.fail(path, f"got {value!r}; allowed: {_type_name(tp)}")
    if origin is Literal:
        if value not in get_args(tp):
            ctx.fail(path, f"got {value!r}; allowed: {_type_name(tp)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            ctx.fail(path, f"expected a mapping of {tp.__name__} keys, got {value!r}")
        return _build(tp, value, path, ctx)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            ctx.fail(path, f"expected {_type_name(tp)}, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                ctx.fail(path, f"expected {_type_name(tp)} (exactly {len(args)} values), got {len(value)}")
            items = [_convert(v, a, (*path, str(i)), ctx, meta) for i, (v, a) in enumerate(zip(value, args))]
        else:
            inner = args[0] if args else Any
            items = [_convert(v, inner, (*path, str(i)), ctx, meta) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            ctx.fail(path, f"expected a mapping, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {str(k): _convert(v, vt, (*path, str(k)), ctx, None) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            ctx.fail(path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            ctx.fail(path, f"expected an integer, got {value!r}")
        out: Any = value
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            ctx.fail(path, f"expected a number, got {value!r}")
        out = float(value)
        if not math.isfinite(out):
            ctx.fail(path, f"got {value!r}; a finite number is required (not .nan or .inf)")
    elif tp is str:
        if not isinstance(value, str):
            ctx.fail(path, f"expected a string, got {value!r}")
        out = value
    else:
        out = value
    if meta:
        _check_bounds(out, path, ctx, meta)
    return out


def _check_bounds(value: Any, path: tuple[str, ...], ctx: _Ctx, meta: dict) -> None:
    choices = meta.get("choices")
    if choices and value not in choices:
        ctx.fail(path, f"got {value!r}; allowed: {', '.join(repr(c) for c in choices)}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        ge, le, gt, lt = meta.get("ge"), meta.get("le"), meta.get("gt"), meta.get("lt")
        rng = []
        if ge is not None:
            rng.append(f">= {ge}")
        if gt is not None:
            rng.append(f"> {gt}")
        if le is not None:
            rng.append(f"<= {le}")
        if lt is not None:
            rng.append(f"< {lt}")
        bad = ((ge is not None and value < ge) or (gt is not None and value <= gt)
               or (le is not None and value > le) or (lt is not None and value >= lt))
        if bad:
            ctx.fail(path, f"{value!r} is out of range; allowed: {' and '.join(rng)}")


def _build(cls: type, data: dict, path: tuple[str, ...], ctx: _Ctx) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            allowed = ", ".join(sorted(fields))
            ctx.fail((*path, str(key)), f"unknown key for {cls.__name__}; allowed keys: {allowed}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], (*path, name), ctx, dict(f.metadata) or None)
        elif f.default is MISSING and f.default_factory is MISSING:
            ctx.fail((*path, name), f"required key is missing ({_type_name(hints[name])})")
    try:
        obj = cls(**kwargs)
    except (ValueError, TypeError) as e:
        ctx.fail(path, str(e))
    check = getattr(obj, "check", None)
    if callable(check):
        try:
            check()
        except ValueError as e:
            # a check() may name the offending key as "key: message"
            msg = str(e)
            key, sep, rest = msg.partition(": ")
            if sep and key in fields:
                ctx.fail((*path, key), rest)
            ctx.fail(path, msg)
    return obj


def build(cls: type, data: dict | None, doc: YamlDoc | None = None, path: tuple[str, ...] = ()) -> Any:
    """Build the dataclass ``cls`` from ``data``; ``doc`` supplies the file and line numbers."""
    return _build(cls, data or {}, path, _Ctx(doc))


def describe(cls: type, indent: int = 0) -> str:
    """A YAML-like listing of ``cls``'s fields with their defaults and documentation."""
    pad = " " * indent
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        doc = f.metadata.get("doc", "")
        if dataclasses.is_dataclass(tp):
            out.append(f"{pad}{f.name}:  # {doc}")
            out.append(describe(tp, indent + 2))
            continue
        default = f.default if f.default is not MISSING else (
            f.default_factory() if f.default_factory is not MISSING else "(required)")
        out.append(f"{pad}{f.name}: {default!r}  # {doc}")
    return "\n".join(out)


def merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` laid on it key by key (nested mappings merged, anything else replaced)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def with_overrides(config: Any, **sections: dict[str, Any]) -> Any:
    """A copy of a frozen dataclass of option sections (such as :class:`fitngp.config.Config`)
    with some keys of some sections replaced, each section built and validated again."""
    import dataclasses

    changes = {}
    for name, values in sections.items():
        current = getattr(config, name)
        changes[name] = build(type(current), merge(dataclasses.asdict(current), values), None, (name,))
    return dataclasses.replace(config, **changes)
