"""Configuration dataclasses from plain mappings (YAML sections), validated once at the edge."""

from __future__ import annotations

from dataclasses import fields
from typing import TypeVar

T = TypeVar("T")


def dataclass_from_dict(cls: type[T], data: dict, where: str) -> T:
    """`cls(**data)`, with unknown keys and invalid values reported as `where: ...`."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    try:
        return cls(**data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None
