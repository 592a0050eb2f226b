"""Configuration dataclasses from plain mappings (YAML sections), validated once at the edge.

Each dataclass declares its bounds on its fields (`Annotated[float, bounded(0, 1)]`); pydantic checks
a mapping against them here, strictly (a `true` is no number, a string no float). Code that
builds a configuration directly gets the dataclass's own `__post_init__` checks only.
"""

from __future__ import annotations

from dataclasses import fields
from functools import cache
from typing import Any, TypeVar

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
