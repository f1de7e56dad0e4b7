"""Typed, frozen dataclass configs loaded from TOML, with command-line overrides.

Every stage has a frozen dataclass config. ``load_config(Cls, path, overrides)`` reads a TOML table
(optionally a named section), checks every key against the dataclass fields and their types, fills
defaults, and applies overrides (flags that the user passed explicitly). Fields without a default
are mandatory: a recipe that omits them is rejected with the missing key named.

Every float must be finite (TOML and the command line both accept ``nan`` and ``inf``, which
would pass every ``x < lo`` range check and poison the build or the training) unless its field
says ``field(..., metadata={"allow_inf": True})``; ``nan`` is never accepted. A recipe read by
section may only hold the tables EndoMix knows, so a misspelled ``[build_sfmm]`` is refused.

Nested dataclasses are TOML sub-tables (``[build_sfm.refine]``). Overrides reach into them by dotted
keys (``labels.max_gap``: :func:`merge`, and :func:`override` for a config in code). A config whose
keys moved into sub-tables gives ``moved_key(key) -> "table.name"``, so an old key is refused with
its new place in one line.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from endomix.errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")

# The tables of sectioned recipes (pipelines/*.toml): one per command, and the Endo-Mix6 recipe's.
KNOWN_TABLES = frozenset({"simulate", "clip", "build_synthetic", "build_depth", "build_sfm", "match", "eval",
                          "mix", "sources"})


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, with a one-line error for a missing or malformed file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"config file not found: {p} (pass a TOML recipe, e.g. pipelines/synthetic.toml)")
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"config file {p} is not UTF-8 text (bad byte at offset {exc.start}); save it as "
                         "UTF-8") from None
    except OSError as exc:
        raise InputError(f"cannot read config file {p}: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"config file {p} is not valid TOML: {exc}") from None


def _coerce(value: Any, tp: Any, key: str, allow_inf: bool = False) -> Any:
    """Check and convert one value to the annotated type (ints to floats, lists to tuples).

    Floats must be finite; ``allow_inf`` admits +-inf (never nan).
    """
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, allow_inf)
            except InputError as exc:
                errors.append(str(exc))
        raise InputError(errors[0] if errors else f"config key '{key}': bad value {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise InputError(f"config key '{key}' must be one of {list(allowed)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"config key '{key}' must be a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise InputError(f"config key '{key}' must have {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, key, allow_inf) for v, a in zip(value, args, strict=True))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, key, allow_inf) for v in value]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"config key '{key}' must be a table, got {value!r}")
        return dict(value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise InputError(f"config key '{key}' must be a table, got {value!r}")
        return from_dict(tp, value, prefix=f"{key}.")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"config key '{key}' must be a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an int too large for a float
            raise InputError(f"config key '{key}' is too large, got {value!r}") from None
        if math.isnan(value) or (math.isinf(value) and not allow_inf):
            raise InputError(f"config key '{key}' must be a finite number, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"config key '{key}' must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"config key '{key}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"config key '{key}' must be a string, got {value!r}")
        return value
    if tp is Path:
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "", section: str | None = None) -> T:
    """Build a dataclass from a plain dict, rejecting unknown keys and filling defaults.

    A config whose keys moved into nested tables says where each old key went: ``cls.moved_key(key)``
    gives its dotted new place, and the error names it under ``[section.table]``.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    moved = getattr(cls, "moved_key", None)
    for key in unknown if callable(moved) else ():
        if (new := moved(key)) is not None:
            table, _, name = new.rpartition(".")
            where = ".".join(p for p in (section, table) if p)
            raise InputError(f"{getattr(cls, 'config_name', cls.__name__)} config: '{key}' moved to [{where}] {name}")
    if unknown:
        raise InputError(
            f"unknown config key '{prefix}{unknown[0]}' for {cls.__name__}; valid keys: {', '.join(sorted(names))}"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], prefix + f.name,
                                     bool(f.metadata.get("allow_inf", False)))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise InputError(f"config key '{prefix}{f.name}' is mandatory for {cls.__name__} and is missing")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate()
    return obj


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` flags as dotted-key overrides; each VALUE is parsed as a TOML value (``0.5``,
    ``true``, ``"text"``, ``[1, 2]``), never evaluated as code. A bare word is taken as a string."""
    import tomllib

    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key or not all(p.isidentifier() for p in key.split(".")):
            raise InputError(f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. data.augment.p_warp=0.5")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            if not raw.strip() or any(c in raw for c in "[]{}\"=\n"):
                msg = f"--set {item!r}: the value is not a TOML value (quote text: KEY='\"text\"')"
                raise InputError(msg) from None
            value = raw.strip()
        out[key] = value
    return out


def load_config(
    cls: type[T],
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    section: str | None = None,
) -> T:
    """Load ``cls`` from an optional TOML file (optionally one ``[section]``), then apply overrides.

    Overrides whose value is ``None`` are ignored, so CLI options can default to ``None`` and only
    the flags a user actually passed replace the recipe's values. Dotted keys reach nested tables.
    """
    data: dict[str, Any] = {}
    if path is not None:
        raw = read_toml(path)
        if section is not None:
            if section not in raw:
                raise InputError(f"config file {path} has no [{section}] table")
            known = KNOWN_TABLES | {section}
            unknown = sorted(set(raw) - known)
            if unknown:
                raise InputError(f"config file {path} has an unknown table or key [{unknown[0]}]; known tables: "
                                 f"{', '.join(sorted(known))} (a misspelling?)")
            raw = raw[section]
            if not isinstance(raw, dict):
                raise InputError(f"config file {path}: [{section}] must be a table")
        data = dict(raw)
    return from_dict(cls, merge(data, overrides or {}), section=section)


def merge(data: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a recipe table, not changed) with ``overrides`` applied: ``None`` values skipped,
    dotted keys (``labels.max_gap``) and nested dicts reaching into nested tables."""
    out = dict(data)
    for key, value in overrides.items():
        if value is None:
            continue
        head, _, rest = key.partition(".")
        if rest or isinstance(value, dict):
            sub = out.get(head, {})
            if not isinstance(sub, dict):
                raise InputError(f"config key '{head}' must be a table, got {sub!r}")
            out[head] = merge(sub, {rest: value} if rest else value)
        else:
            out[key] = list(value) if isinstance(value, tuple) else value
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-able dict of a (nested) dataclass config, for manifests and checkpoints."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


def json_default(o: Any) -> Any:
    """``json.dumps(..., default=json_default)``: NumPy scalars and arrays as Python numbers and lists,
    anything else as its ``str``."""
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def override(cfg: T, changes: dict[str, Any]) -> T:
    """``cfg`` with fields replaced, dotted keys reaching nested configs: ``{"labels.max_gap": 10}``
    (``dataclasses.replace`` one level at a time; nothing is validated, as with ``replace``)."""
    nested: dict[str, dict[str, Any]] = {}
    top: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[key] = value
    for head, sub in nested.items():
        top[head] = override(top.get(head, getattr(cfg, head)), sub)
    return dataclasses.replace(cfg, **top)  # type: ignore[type-var]
