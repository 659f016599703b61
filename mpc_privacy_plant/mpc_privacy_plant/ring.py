"""A list that keeps only its newest entries: the per-step records of a long-running node (issue 17).

The plant's log and the proxy's decisions grew by one entry per step for as long as the node ran
(``ros2 run`` with ``steps = 0`` runs until stopped). :class:`BoundedList` is a ``list`` — indexing,
slicing, ``len``, iteration and :func:`numpy.asarray` work as before, so a session that keeps its
whole run (limit ≥ its steps) reads it unchanged — that drops its oldest entries once it holds
more than ``limit``: it trims in chunks of :data:`TRIM_FRACTION` × ``limit`` so that an append
costs amortised O(1), and it never holds more than ``limit + ceil(TRIM_FRACTION × limit)`` entries.
:attr:`BoundedList.dropped` counts what was trimmed, so entry ``i`` is step ``dropped + i`` of a
per-step record.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import SupportsIndex, TypeVar

T = TypeVar("T")

#: Extra entries (as a fraction of the limit) held before a trim; the trim removes them at once.
TRIM_FRACTION = 0.25


class BoundedList(list[T]):
    """A ``list`` of at most ``limit + ceil(TRIM_FRACTION · limit)`` newest entries (``limit = 0``: unbounded).

    Only :meth:`append` and :meth:`extend` trim; the other ``list`` methods behave as usual.
    """

    def __init__(self, limit: int = 0, items: Iterable[T] = ()) -> None:
        if limit < 0:
            raise ValueError(f"limit must be >= 0 (0 = unbounded), got {limit}")
        super().__init__(items)
        self.limit = int(limit)
        #: Entries trimmed so far (the absolute index of ``self[0]``).
        self.dropped = 0
        self._trim()

    @property
    def capacity(self) -> int | None:
        """Most entries ever held at once (``None``: unbounded)."""
        return self.limit + math.ceil(TRIM_FRACTION * self.limit) if self.limit else None

    def _trim(self) -> None:
        cap = self.capacity
        if cap is not None and len(self) > cap:
            excess = len(self) - self.limit
            del self[:excess]
            self.dropped += excess

    def append(self, item: T) -> None:
        """Append ``item``; drop the oldest entries down to ``limit`` once the capacity is exceeded."""
        super().append(item)
        self._trim()

    def extend(self, items: Iterable[T]) -> None:
        """Append every entry of ``items``, then trim like :meth:`append`."""
        super().extend(items)
        self._trim()

    def total(self) -> int:
        """Entries ever appended (held plus dropped)."""
        return self.dropped + len(self)

    def __iadd__(self, items: Iterable[T]) -> BoundedList[T]:  # type: ignore[override,misc]
        self.extend(items)
        return self

    def insert(self, index: SupportsIndex, item: T) -> None:
        """Insert like ``list.insert``, then trim like :meth:`append`."""
        super().insert(index, item)
        self._trim()
