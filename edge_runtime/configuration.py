"""Configuration dataclasses from plain mappings (YAML sections), validated once at the edge.

Each dataclass declares its bounds on its fields (`Annotated[float, bounded(0, 1)]`), once; pydantic
checks them, strictly (a `true` is no number, a string no float), both on a mapping read from a
file (`dataclass_from_dict`) and on a configuration built in code (`check_bounds`, called from the
dataclass's `__post_init__`, which adds only the checks that span fields).
"""

from __future__ import annotations

from dataclasses import fields
from functools import cache
from typing import Any, TypeVar, get_type_hints

from pydantic import Field, TypeAdapter, ValidationError

from bounded_yaml import clip, short

T = TypeVar("T")


def bounded(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False) -> Any:
    """A strict finite float in [lo, hi] (or (lo, hi] with `open_lo`): `Annotated[float, bounded(0, 1)]`."""
    if open_lo:
        return Field(gt=lo, le=hi, strict=True, allow_inf_nan=False)
    return Field(ge=lo, le=hi, strict=True, allow_inf_nan=False)


def count(lo: int, hi: int) -> Any:
    """A strict integer in [lo, hi]: `Annotated[int, count(1, 10)]`."""
    return Field(ge=lo, le=hi, strict=True)


@cache
def _adapter(cls: type) -> TypeAdapter:
    return TypeAdapter(cls)


_FIELD_ADAPTERS: dict[type, tuple[tuple[str, TypeAdapter], ...]] = {}


def _field_adapters(cls: type) -> tuple[tuple[str, TypeAdapter], ...]:
    """One adapter per field, built once per class (its annotations read with their bounds)."""
    if cls not in _FIELD_ADAPTERS:
        hints = get_type_hints(cls, include_extras=True)
        _FIELD_ADAPTERS[cls] = tuple((f.name, TypeAdapter(hints[f.name])) for f in fields(cls))
    return _FIELD_ADAPTERS[cls]


def check_bounds(instance: object, where: str) -> None:
    """Every field of a configuration dataclass against the bounds and choices it declares; a
    ValueError names `where.field`, the value and the bound."""
    for name, adapter in _field_adapters(type(instance)):
        value = getattr(instance, name)
        try:
            adapter.validate_python(value)
        except ValidationError as exc:
            msg = exc.errors(include_url=False)[0]["msg"]
            raise ValueError(f"{where}.{name}: {short(value)}: {msg}") from None


def dataclass_from_dict(cls: type[T], data: dict, where: str) -> T:
    """`cls(**data)`, validated against its field bounds; unknown keys and invalid values are
    reported as `where: key: value: why`."""
    spec: Any = cls  # a dataclass type (the TypeVar cannot say so)
    known = {f.name for f in fields(spec)}
    unknown = sorted(str(k) for k in set(data) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    try:
        return _adapter(spec).validate_python(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        if not err["loc"]:  # the dataclass's own cross-field checks
            raise ValueError(f"{where}: {str(err['msg']).removeprefix('Value error, ')}") from None
        key = ".".join(str(p) for p in err["loc"])
        raise ValueError(f"{where}.{key}: {short(err['input'])}: {err['msg']}") from None
    except (TypeError, ValueError) as exc:  # the dataclass's own checks (__post_init__)
        raise ValueError(f"{where}: {clip(str(exc), 300)}") from None
