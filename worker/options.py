"""Job options from config metadata: one mechanism for every method (sfm, gaussians, nerf).

A config dataclass marks the fields a job may set with `option(...)` (a help line, a range or choices); the
options document (`GET /api/v1/options`), the server's validation, the CLI's `-o KEY=VALUE` and the web form
all read `describe(...)`, so they agree by construction. Nested configs (a dataclass of dataclasses, grouped
by concern) are addressed by their leaf field names, which must be unique across the groups."""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import MISSING, Field, fields, is_dataclass, replace
from typing import Any, Literal, get_args, get_origin

OPTION = "photofield.option"


def option(default: Any = MISSING, help: str = "", *, min: float | None = None, max: float | None = None,
           choices: list[Any] | None = None, offered: bool = True, default_factory: Any = MISSING) -> Any:
    """A config field a job may set (offered=False: settable by presets and -o only, not offered to users).
    Choices default to the field's Literal type."""
    meta = {OPTION: {"help": help, "min": min, "max": max, "choices": choices, "offered": offered}}
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _leaves(cfg: Any, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Field, Any, Any]]:
    """(path, field, type, value) of every leaf field of a (nested) config instance."""
    out = []
    hints = _hints(type(cfg))
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if is_dataclass(value) and not isinstance(value, type):
            out += _leaves(value, path + (f.name,))
        else:
            out.append((path + (f.name,), f, hints.get(f.name), value))
    return out


def _named(cfg: Any) -> dict[str, tuple[tuple[str, ...], Field, Any, Any]]:
    """The leaves by name, in field order; a name in two groups is refused (options could not address both)."""
    out: dict[str, tuple[tuple[str, ...], Field, Any, Any]] = {}
    for leaf in _leaves(cfg):
        name = leaf[0][-1]
        if name in out:
            raise ValueError(f"config field name {name!r} is in two places: {'.'.join(out[name][0])} and "
                             f"{'.'.join(leaf[0])}")
        out[name] = leaf
    return out


def _kind(tp: Any) -> tuple[str, list[Any] | None]:
    """The options document's type for a field's annotation, and the choices of a Literal."""
    if get_origin(tp) is Literal:
        return "choice", list(get_args(tp))
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _kind(args[0]) if len(args) == 1 else ("string", None)
    return {bool: "bool", int: "int", float: "float", str: "string"}.get(tp, "json"), None


def describe(cfg: Any, offered_only: bool = True) -> list[dict[str, Any]]:
    """The options document of a config instance (its values are the defaults shown): one entry per option
    field, {name, type, default, min, max, choices, help}."""
    out = []
    for _, f, tp, value in _named(cfg).values():
        meta = f.metadata.get(OPTION)
        if meta is None or (offered_only and not meta["offered"]):
            continue
        kind, lit = _kind(tp)
        out.append({"name": f.name, "type": kind, "default": value, "min": meta["min"], "max": meta["max"],
                    "choices": meta["choices"] or lit, "help": meta["help"]})
    return out


def _coerce(name: str, value: Any, tp: Any) -> Any:
    kind, lit = _kind(tp)
    try:
        if kind == "bool":
            return value.strip().lower() in ("1", "true", "yes", "on") if isinstance(value, str) else bool(value)
        if kind == "int":
            return int(value)
        if kind == "float":
            return float(value)
        if kind == "choice":
            match = [c for c in lit if str(c) == str(value)]
            if not match:
                raise ValueError(f"option {name}: {value!r} is not one of {', '.join(map(str, lit))}")
            return match[0]
    except (TypeError, ValueError) as e:
        if isinstance(e, ValueError) and str(e).startswith("option "):
            raise
        raise ValueError(f"option {name}: {value!r} is not a {kind}") from e
    if get_origin(tp) is tuple or tp is tuple:
        return tuple(tuple(x) if isinstance(x, list) else x for x in value)
    return value


def apply(cfg: Any, options: dict[str, Any] | None, strict: bool = False, ranges: bool = True) -> Any:
    """`cfg` with options set by leaf name (None means the default; types coerced from strings; ranges
    checked unless `ranges` is False). Unknown names are ignored, or (strict) refused."""
    leaves = {name: (path, f, tp) for name, (path, f, tp, _) in _named(cfg).items()}
    for name, value in (options or {}).items():
        if value is None:
            continue
        if name not in leaves:
            if strict:
                raise ValueError(f"unknown option {name!r}")
            continue
        path, f, tp = leaves[name]
        v = _coerce(name, value, tp)
        meta = f.metadata.get(OPTION) or {}
        lo, hi = meta.get("min"), meta.get("max")
        if ranges and isinstance(v, int | float) and not isinstance(v, bool) and (
                lo is not None and v < lo or hi is not None and v > hi):
            raise ValueError(f"option {name}={v} outside [{lo}, {hi}]")
        cfg = set_leaf(cfg, path, v)
    return cfg


def set_leaf(cfg: Any, path: tuple[str, ...], value: Any) -> Any:
    """A copy of a nested config with the field at `path` replaced."""
    if len(path) == 1:
        return replace(cfg, **{path[0]: value})
    return replace(cfg, **{path[0]: set_leaf(getattr(cfg, path[0]), path[1:], value)})


def with_changes(cfg: Any, **changes: Any) -> Any:
    """A preset as a small diff: `cfg` with leaf fields (by name, in any group) changed."""
    leaves = {name: leaf[0] for name, leaf in _named(cfg).items()}
    for name, value in changes.items():
        if name not in leaves:
            raise KeyError(f"no config field {name!r}")
        cfg = set_leaf(cfg, leaves[name], value)
    return cfg


def flat(cfg: Any) -> dict[str, Any]:
    """Leaf name → value (reports, resume keys)."""
    return {name: leaf[3] for name, leaf in _named(cfg).items()}


def validate(doc: list[dict[str, Any]], options: dict[str, Any]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Options sent as JSON against an options document: (the valid ones, errors for the rest)."""
    spec = {o["name"]: o for o in doc}
    clean: dict[str, Any] = {}
    errors = []
    for k, v in (options or {}).items():
        o = spec.get(k)
        if o is None:
            errors.append({"loc": ["body", "options", k], "msg": "unknown option"})
            continue
        t = o["type"]
        ok = (t == "int" and isinstance(v, int) and not isinstance(v, bool)) or \
             (t == "float" and isinstance(v, int | float) and not isinstance(v, bool)) or \
             (t == "bool" and isinstance(v, bool)) or (t == "string" and isinstance(v, str)) or \
             (t == "choice" and v in (o.get("choices") or []))
        if ok and t in ("int", "float") and (o.get("min") is not None and v < o["min"]
                                             or o.get("max") is not None and v > o["max"]):
            ok = False
        if not ok:
            errors.append({"loc": ["body", "options", k],
                           "msg": f"invalid value {v!r} ({t}, range {o.get('min')}..{o.get('max')}, "
                                  f"choices {o.get('choices')})"})
            continue
        clean[k] = v
    return clean, errors
