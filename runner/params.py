"""Check stage params against the stage's frozen ``Params`` dataclass (keys.py layers them): unknown keys refused
with "did you mean", values type-checked (int, float, bool, str, ``X | None``, ``Literal``, ``tuple``/``list``)
and normalised to canonical JSON values."""
from __future__ import annotations

import ast
import contextlib
import dataclasses
import difflib
import inspect
import types
import typing
from typing import Any, Literal, Union, get_args, get_origin


class ParamError(Exception):
    """(key, message): the caller adds file:line."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


def did_you_mean(name: str, options) -> str:
    m = difflib.get_close_matches(str(name), [str(o) for o in options], n=1, cutoff=0.5)
    return f"; did you mean {m[0]!r}?" if m else f"; known: {', '.join(sorted(map(str, options))) or 'none'}"


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


SCALARS = {  # type: (accepts, what the message says is expected)
    bool: (lambda v: isinstance(v, bool), "true/false"),
    int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    float: (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
    str: (lambda v: isinstance(v, str), "a string"),
    type(None): (lambda v: v is None, "null"),
}


def check_value(value: Any, hint: Any, where: str) -> Any:
    """Return ``value`` converted to the JSON-canonical form of ``hint`` or raise TypeError."""
    origin, args = get_origin(hint), get_args(hint)
    if hint is Any:
        return value
    if origin in (Union, types.UnionType):
        for h in args:
            with contextlib.suppress(TypeError):
                return check_value(value, h, where)
        raise TypeError(f"{where}: expected {_type_name(hint)}, got {value!r}")
    if origin is Literal:
        if value in args and type(value) in {type(a) for a in args}:
            return value
        hint_yaml = " (YAML reads a bare on/off as a boolean: quote it)" if isinstance(value, bool) and "on" in args else ""
        raise TypeError(f"{where}: expected one of {list(args)}, got {value!r}{hint_yaml}")
    if hint in SCALARS:
        ok, what = SCALARS[hint]
        if not ok(value):
            raise TypeError(f"{where}: expected {what}, got {value!r}")
        return float(value) if hint is float else value
    if origin in (tuple, list) or hint in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise TypeError(f"{where}: expected {len(args)} items, got {len(value)}")
            return [check_value(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        return [check_value(v, args[0] if args else Any, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected a mapping, got {value!r}")
        return {str(k): v for k, v in value.items()}
    raise TypeError(f"{where}: unsupported Params type {_type_name(hint)}")


def field_docs(params_cls: type | None) -> dict[str, str]:
    """The first line of the docstring under each dataclass field (the string literal after it); {} for None."""
    try:
        body = ast.parse(inspect.getsource(params_cls)).body[0].body   # the source of a class is its one statement
    except (OSError, TypeError, SyntaxError):
        return {}
    return {a.target.id: b.value.value.strip().splitlines()[0] for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def _default(f: dataclasses.Field) -> Any:
    """A field's default (its factory's value), or MISSING when it has none."""
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def defaults(params_cls: type | None) -> dict[str, Any]:
    """Default values of every field as canonical JSON values."""
    if params_cls is None:
        return {}
    hints = typing.get_type_hints(params_cls)
    return {f.name: check_value(d, hints[f.name], f.name) for f in dataclasses.fields(params_cls)
            if (d := _default(f)) is not dataclasses.MISSING}


def check_overrides(params_cls: type | None, overrides: dict, stage: str) -> dict[str, Any]:
    """Check one layer of overrides; returns canonical values. Raises ParamError(key, msg)."""
    if not isinstance(overrides, dict):
        raise ParamError("", f"params of stage {stage!r} must be a mapping, got {overrides!r}")
    if params_cls is None:  # stages without a Params dataclass (shell commands) take free params
        return dict(overrides)
    hints, out = typing.get_type_hints(params_cls), {}
    for k, v in overrides.items():
        if k not in hints:
            raise ParamError(k, f"stage {stage!r} has no param {k!r}{did_you_mean(k, hints)}")
        try:
            out[k] = check_value(v, hints[k], f"{stage}.{k}")
        except TypeError as e:
            raise ParamError(k, str(e)) from None
    return out


def _is_tuple(h: Any) -> bool:
    return h is not None and (get_origin(h) is tuple or tuple in get_args(h) or any(get_origin(a) is tuple for a in get_args(h)))


def build(params_cls: type | None, resolved: dict[str, Any]) -> Any:
    """Instantiate the Params dataclass from resolved canonical values (lists -> tuples)."""
    if params_cls is None:
        return dict(resolved)
    hints = typing.get_type_hints(params_cls)
    kw = {k: tuple(v) if isinstance(v, list) and _is_tuple(hints.get(k)) else v for k, v in resolved.items()}
    missing = [f.name for f in dataclasses.fields(params_cls) if f.name not in kw and _default(f) is dataclasses.MISSING]
    if missing:
        raise ParamError(missing[0], f"required param {missing[0]!r} has no value; set it in pipeline.yaml or scene.yaml")
    return params_cls(**kw)
