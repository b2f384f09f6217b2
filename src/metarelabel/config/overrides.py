"""``key=value`` overrides of a config tree, with the field's type checks.

Keys are dotted paths into the *instance*: the ``relabel`` section of a run holds the chosen strategy's own
dataclass, so ``relabel.k`` is a key only where that class has a ``k``. This module knows nothing of algorithms;
``config/presets.py`` switches the ``relabel`` section's class when the algorithm changes.
"""

from __future__ import annotations

import ast
import difflib
import inspect
import json
import types
import typing
from collections.abc import Mapping
from dataclasses import fields, is_dataclass, replace
from typing import Any, Literal

from metarelabel.config.schema import ConfigError


def unknown(what: str, name: str, valid: list[str]) -> str:
    """``unknown <what> 'name' (did you mean ...?); valid: ...``."""
    close = difflib.get_close_matches(name, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown {what} {name!r}{hint}; valid: {', '.join(valid)}"


def all_keys(obj: Any, prefix: str = "") -> list[str]:
    """Every dotted leaf key of a config instance (or of a config class, whose section types are its hints)."""
    cls = obj if isinstance(obj, type) else type(obj)
    hints = typing.get_type_hints(cls)
    keys: list[str] = []
    for f in fields(cls):
        sub = getattr(obj, f.name) if not isinstance(obj, type) else hints[f.name]
        if is_dataclass(sub):
            keys += all_keys(sub, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def coerce(key: str, value: Any, tp: Any) -> Any:
    """Convert ``value`` (possibly a string from the command line) to type ``tp`` or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce(key, value, a)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: invalid value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: {value!r} is not allowed; allowed: {', '.join(map(str, args))}")
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{key}: expected a boolean (true/false), got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.replace("_", ""))
            except ValueError:
                try:
                    f = float(value)
                except ValueError:
                    f = float("nan")
                if f == f and f.is_integer() and abs(f) < 2**62:
                    return int(f)
        raise ConfigError(f"{key}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    if origin is tuple:
        if isinstance(value, str):
            try:
                value = ast.literal_eval(value) if value.strip() else ()
            except (ValueError, SyntaxError) as e:
                raise ConfigError(f"{key}: expected a tuple like (64, 64), got {value!r}") from e
            if isinstance(value, int):
                value = (value,)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a tuple, got {value!r}")
        elem = args[0] if args else Any
        return tuple(coerce(f"{key}[{i}]", v, elem) for i, v in enumerate(value))
    if origin is dict:
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as e:
                raise ConfigError(f"{key}: expected a JSON object, got {value!r}") from e
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is Any:
        if isinstance(value, str):
            try:
                return ast.literal_eval(value)
            except (ValueError, SyntaxError):
                return value
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")


def set_key(cfg: Any, key: str, value: Any, root: Any = None) -> Any:
    """``cfg`` with the dotted ``key`` set to ``value`` (parsed by the field's type); a mapping sets a section.

    ``root`` (default ``cfg``) is the tree whose keys an "unknown key" error lists.
    """
    return _set(cfg, key.split("."), value, key, cfg if root is None else root)


def set_keys(cfg: Any, overrides: Mapping[str, Any]) -> Any:
    """Apply ``{"agent.kl_lambda": "0.5", ...}`` in order (strings are parsed by the field's type)."""
    for key, value in overrides.items():
        cfg = set_key(cfg, key, value)
    return cfg


def _set(cfg: Any, path: list[str], value: Any, full_key: str, root: Any) -> Any:
    cls = type(cfg)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in fields(cls)]
    head = path[0]
    if head not in names:
        prefix = full_key[: len(full_key) - len(".".join(path))]
        valid = [k for k in all_keys(root) if k.startswith(prefix)] or all_keys(root)
        if prefix and not [f for f in fields(cls)]:
            raise ConfigError(f"unknown config key {full_key!r}: the {prefix.rstrip('.')} section has no settings here")
        raise ConfigError(unknown("config key", full_key, valid))
    tp = hints[head]
    cur = getattr(cfg, head)
    if is_dataclass(cur):
        if len(path) == 1:
            if isinstance(value, Mapping):
                for k, v in value.items():
                    cur = _set(cur, [k], v, f"{full_key}.{k}", root)
                return replace(cfg, **{head: cur})
            if not fields(cur):
                raise ConfigError(f"{full_key}: is a section without settings here; it takes none")
            raise ConfigError(f"{full_key}: is a section; set one of its keys, e.g. {full_key}.{fields(cur)[0].name}")
        return replace(cfg, **{head: _set(cur, path[1:], value, full_key, root)})
    if typing.get_origin(tp) is dict and len(path) > 1:
        # env.params.goal_radius=1.5 sets one entry of a free-form mapping
        new = dict(cur)
        new[".".join(path[1:])] = coerce(full_key, value, Any)
        return replace(cfg, **{head: new})
    if len(path) > 1:
        raise ConfigError(unknown("config key", full_key, all_keys(root)))
    return replace(cfg, **{head: coerce(full_key, value, tp)})


def parse_override_args(items: list[str]) -> dict[str, str]:
    """``["a.b=1", "c=x"]`` -> ``{"a.b": "1", "c": "x"}``; raise ConfigError on items without ``=``."""
    out: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value (e.g. agent.kl_lambda=0.5)")
        k, v = item.split("=", 1)
        out[k.strip()] = v
    return out


def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings (the string literal under each field) of a dataclass and its bases."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not is_dataclass(klass):
            continue
        try:
            tree = ast.parse(inspect.getsource(klass))
        except (OSError, TypeError):  # defined interactively: no source to read
            continue
        body = tree.body[0].body  # type: ignore[attr-defined]
        for a, b in zip(body, body[1:], strict=False):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
                docs[a.target.id] = " ".join(str(b.value.value).split())  # type: ignore[union-attr]
    return docs


def type_name(tp: Any) -> str:
    """A field's type as it is written in the source: ``int``, ``tuple[int, ...]``, ``int | None``."""
    return tp.__name__ if isinstance(tp, type) else str(tp).replace("typing.", "")


def config_help(obj: Any, prefix: str = "") -> list[tuple[str, str, str]]:
    """``(dotted key, type, docstring)`` for every leaf field of a config instance or class."""
    cls = obj if isinstance(obj, type) else type(obj)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    out: list[tuple[str, str, str]] = []
    for f in fields(cls):
        sub = getattr(obj, f.name) if not isinstance(obj, type) else hints[f.name]
        if is_dataclass(sub):
            out += config_help(sub, prefix + f.name + ".")
        else:
            out.append((prefix + f.name, type_name(hints[f.name]), docs.get(f.name, "")))
    return out
