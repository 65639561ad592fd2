"""Values that depend only on a model and its data's kind, remembered across calls.

A study calibrates from one start hundreds of times, and a fit's tests ask for the same
geometry's quantities again and again: each such value is made once and kept under a key
of the bytes it depends on. The keys a run meets are few and recur, so a full memo is
simply emptied (no eviction order to keep).
"""

from __future__ import annotations

import contextvars
import dataclasses
import enum
import hashlib
import weakref
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from typing import Any, Generic, TypeVar

import numpy as np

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
            self.clear()
        value = self._values[key] = make()
        return value

    def clear(self) -> None:
        """Forget every value."""
        self._values.clear()


_PLAIN = frozenset({type(None), bool, int, float, complex, str, bytes})


class _UnkeyedError(Exception):
    """A value of a type whose content :func:`content_digest` does not know."""


def content_digest(value: Any) -> bytes | None:
    """A digest of everything ``value`` holds (16 bytes), or None where it holds something
    whose content is not plain data.

    Dataclasses by their fields (and type), tuples, lists, sets and dicts by their items,
    arrays by dtype, shape and bytes, numbers, strings, enums and None by value: two values
    of equal digests are equal in every field, so a pure function of them may be
    remembered under it. Anything else (an object with state of its own) gives None, and
    the caller computes afresh: a missed field can cost time, never a wrong answer.
    """
    h = hashlib.blake2b(digest_size=16)
    try:
        _feed(h, value)
    except _UnkeyedError:
        return None
    return h.digest()


_FIELDS: dict[type, tuple[str, ...]] = {}

_HELD: contextvars.ContextVar[dict[int, tuple[weakref.ref, bytes]] | None] = contextvars.ContextVar(
    "casadical_digests", default=None
)


@contextmanager
def digests_held() -> Iterator[None]:
    """Within it, each dataclass instance's digest is kept with the instance (by identity):
    one calibration digests its problem, models and readings for several of its memos, and
    walks each once. Only for a span in which nothing digested is changed in place (a
    calibration's own problems); nested spans are the outermost's."""
    if _HELD.get() is not None:
        yield
        return
    token = _HELD.set({})
    try:
        yield
    finally:
        _HELD.reset(token)


def _instance_digest(v: Any, names: tuple[str, ...]) -> bytes:
    """A dataclass instance's own digest (fed to its container's: the same whether it was
    kept or walked)."""
    held = _HELD.get()
    if held is not None:
        hit = held.get(id(v))
        if hit is not None and hit[0]() is v:
            return hit[1]
    h = hashlib.blake2b(digest_size=16)
    h.update(f"d{type(v).__qualname__}(".encode())
    # the plain fields' values at once, at the end (the others' places marked among them)
    plain: list[Any] = []
    for name in names:
        x = getattr(v, name)
        if type(x) in _PLAIN:
            plain.append(x)
        else:
            plain.append(...)
            _feed(h, x)
    h.update(f"){plain!r};".encode())
    d = h.digest()
    if held is not None:
        try:  # by a weak reference: an instance the call drops is not kept, and its id, reused, not mistaken for it
            held[id(v)] = (weakref.ref(v), d)
        except TypeError:  # an instance that takes no weak reference is walked each time
            pass
    return d


def _feed(h: Any, v: Any) -> None:
    t = type(v)
    if t in _PLAIN or isinstance(v, enum.Enum):
        h.update(f"{t.__name__}:{v!r};".encode())
        return
    if t is np.ndarray:
        if v.dtype.hasobject:
            raise _UnkeyedError
        h.update(f"a{v.dtype.str}{v.shape};".encode())
        h.update(v if v.flags.c_contiguous else np.ascontiguousarray(v))
        return
    if t is tuple or t is list:
        if all(type(x) in _PLAIN for x in v):  # ranges, tolerances, names: their repr is exact
            h.update(f"{t.__name__}{v!r};".encode())
            return
        h.update(f"{t.__name__}{len(v)}[".encode())
        for x in v:
            _feed(h, x)
        h.update(b"]")
        return
    names = _FIELDS.get(t)
    if names is None and dataclasses.is_dataclass(t):
        names = _FIELDS[t] = tuple(f.name for f in dataclasses.fields(t))
    if names is not None:
        h.update(_instance_digest(v, names))
    elif isinstance(v, np.generic) and not v.dtype.hasobject:
        h.update(f"g{v.dtype.str}:".encode() + v.tobytes())
    elif isinstance(v, (set, frozenset, dict)):
        # unordered: the items' own digests (a dict's item: its key's and its value's), sorted
        parts = [content_digest(x) for x in (v.items() if isinstance(v, dict) else v)]
        if None in parts:
            raise _UnkeyedError
        h.update(f"{t.__name__}{len(parts)}{{".encode() + b"".join(sorted(parts)) + b"}")  # type: ignore[arg-type]
    else:
        raise _UnkeyedError
