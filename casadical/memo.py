"""Values that depend only on a model and its data's kind, remembered across calls.

A study calibrates from one start hundreds of times, and a fit's tests ask for the same
geometry's quantities again and again: each such value is made once and kept under a key
of the bytes it depends on. The keys a run meets are few and recur, so a full memo is
simply emptied (no eviction order to keep).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

T = TypeVar("T")


class Memo(Generic[T]):
    """At most ``limit`` values of a pure function, by key.

    Parameters
    ----------
    limit : int
        Values kept; the memo is emptied before a new one beyond it.
    """

    def __init__(self, limit: int) -> None:
        self._limit = limit
        self._values: dict[Hashable, T] = {}

    def get(self, key: Hashable, make: Callable[[], T]) -> T:
        """The value under ``key``, made by ``make()`` (no arguments) where it is not kept."""
        try:
            return self._values[key]
        except KeyError:
            pass
        if len(self._values) >= self._limit:
            self._values.clear()
        value = self._values[key] = make()
        return value
