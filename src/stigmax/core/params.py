"""Typed, validated configuration for environments.

Every scenario splits its settings in two, following gymnax:

* a **config** (frozen dataclass, static): integers that define array shapes, such as the number of
  agent slots or the grid size. Changing one means a new compile.
* **params** (a ``flax.struct`` pytree): every constant the dynamics read (rates, radii, rewards, noise).
  They are traced, so a sweep or domain randomisation is a ``vmap`` over params with one compile.

Fields are declared with :func:`param`, which records the allowed range and a docstring. :func:`apply`
rejects unknown keys and out-of-range values with a message that names the field, the value and what is
allowed, so typos never silently fall back to defaults.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from flax import struct

T = TypeVar("T")

_META = "stigmax"


def param(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: Sequence[Any] | None = None,
    doc: str = "",
    static: bool = False,
) -> Any:
    """Declares a validated dataclass field.

    Args:
        default: the default value; its Python type (bool, int, float, str) is the field's type.
        lo: inclusive lower bound for numbers.
        hi: inclusive upper bound for numbers.
        choices: the allowed values, for enumerations.
        doc: one sentence saying what the field means and its unit.
        static: for ``flax.struct`` params, keep the field out of the pytree (not traced).

    Returns:
        A ``dataclasses.field`` carrying the metadata that :func:`validate` reads.
    """
    meta = {_META: {"lo": lo, "hi": hi, "choices": tuple(choices) if choices else None, "doc": doc}}
    if static:
        return struct.field(pytree_node=False, default=default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def describe(cls_or_obj: Any) -> list[tuple[str, Any, str, str]]:
    """Lists ``(name, default, allowed, doc)`` for every field, for help texts and docs."""
    rows = []
    for f in dataclasses.fields(cls_or_obj):
        meta = f.metadata.get(_META, {})
        rows.append((f.name, f.default, _allowed(meta), meta.get("doc", "")))
    return rows


def _allowed(meta: Mapping[str, Any]) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        return f"{lo} <= value <= {hi}"
    if lo is not None:
        return f"value >= {lo}"
    if hi is not None:
        return f"value <= {hi}"
    return "any value of the field's type"


def _coerce(owner: str, name: str, value: Any, default: Any) -> Any:
    """Converts ``value`` to the type of ``default`` or raises a clear error."""
    kind = type(default)
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        raise ValueError(f"{owner}: '{name}' must be a boolean, got {value!r}")
    if kind is int:
        if isinstance(value, bool):
            raise ValueError(f"{owner}: '{name}' must be an integer, got {value!r}")
        try:
            as_float = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{owner}: '{name}' must be an integer, got {value!r}") from None
        if not as_float.is_integer():
            raise ValueError(f"{owner}: '{name}' must be an integer, got {value!r}")
        return int(as_float)
    if kind is float:
        if isinstance(value, bool):
            raise ValueError(f"{owner}: '{name}' must be a number, got {value!r}")
        try:
            out = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{owner}: '{name}' must be a number, got {value!r}") from None
        if not math.isfinite(out):
            raise ValueError(f"{owner}: '{name}' must be finite, got {value!r}")
        return out
    if kind is str:
        if not isinstance(value, str):
            raise ValueError(f"{owner}: '{name}' must be a string, got {value!r}")
        return value
    return value


def validate(obj: Any, owner: str) -> None:
    """Checks every field of a dataclass instance against its declared range or choices."""
    for f in dataclasses.fields(obj):
        meta = f.metadata.get(_META)
        if meta is None:
            continue
        value = getattr(obj, f.name)
        if not isinstance(value, (bool, int, float, str)):
            continue  # traced or array values are checked where they are built
        bad = False
        if meta["choices"] is not None and value not in meta["choices"]:
            bad = True
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if meta["lo"] is not None and value < meta["lo"]:
                bad = True
            if meta["hi"] is not None and value > meta["hi"]:
                bad = True
        if bad:
            raise ValueError(
                f"{owner}: '{f.name}' = {value!r} is out of range; allowed: {_allowed(meta)}"
            )


def apply(obj: T, overrides: Mapping[str, Any], owner: str) -> T:
    """Returns a copy of ``obj`` with ``overrides`` applied, type-coerced and validated.

    Raises:
        ValueError: for an unknown key (with the closest known keys) or a bad value.
    """
    names = {f.name: f for f in dataclasses.fields(obj)}
    for key in overrides:
        if key not in names:
            raise ValueError(unknown_key_message(owner, key, names))
    coerced = {k: _coerce(owner, k, v, names[k].default) for k, v in overrides.items()}
    out = dataclasses.replace(obj, **coerced)
    validate(out, owner)
    return out


def unknown_key_message(owner: str, key: str, known: Sequence[str] | Mapping[str, Any]) -> str:
    """Builds the error text for an unknown key, suggesting close matches."""
    known_list = sorted(known)
    close = difflib.get_close_matches(key, known_list, n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    return f"{owner}: unknown key '{key}'.{hint} Allowed keys: {', '.join(known_list)}"


def field_names(cls_or_obj: Any) -> list[str]:
    """Names of the dataclass fields, in declaration order."""
    return [f.name for f in dataclasses.fields(cls_or_obj)]


def parse_widths(spec: str | Sequence[int], owner: str, field: str = "hidden") -> tuple[int, ...]:
    """``"256,128,64"`` or ``[256, 128, 64]`` → ``(256, 128, 64)``: layer widths or channel counts
    given as one config string (a YAML scalar or a ``--set`` value); raises naming ``owner`` and
    ``field``."""
    parts = spec.split(",") if isinstance(spec, str) else list(spec)
    try:
        sizes = tuple(int(str(p).strip()) for p in parts)
    except ValueError:
        sizes = ()
    if not sizes or len(sizes) > 16 or any(not 1 <= s <= 4096 for s in sizes):
        raise ValueError(
            f"{owner}: {field!r} = {spec!r} is not allowed; allowed: 1 to 16 comma-separated "
            f"widths, each 1 <= width <= 4096, e.g. '256,128,64'"
        )
    return sizes
