"""The lifecycle every hardware part shares (lerobot's shape): connect, disconnect, a context
manager. Written once here; each backend says only how it opens and closes."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TypeVar

D = TypeVar("D", bound="Device")


class Device(ABC):
    name: str

    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def connect(self) -> None:
        """Open the part; raise the backend's `...Unavailable` error, naming what is missing."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the part; safe to call twice, and after a failed connect."""

    def __enter__(self: D) -> D:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()
