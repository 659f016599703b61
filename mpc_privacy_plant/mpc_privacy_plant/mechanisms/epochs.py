"""Key-epoch bookkeeping shared by the dense and the separate mechanisms (proxy side).

A key epoch is one key with what the proxy derived from it (the cloud-visible structure or
handshake and the per-epoch parts of the per-step data). :class:`EpochBook` numbers the epochs,
gives each a random public *key identifier* (:func:`new_key_id`), keeps the last
:data:`KEEP_EPOCHS` of them and the last :data:`KEEP_INSTANCES` issued instances (for late answers
of the cloud), guarantees that no key repeats an earlier one, says when the current epoch is used
up (Remark "Time-varying transformation": a fresh key every ``rekey_every`` instances) and records
what each rekey cost.

The key identifier labels a key on the wire (structure, instance and solution carry it): a cloud
keeps structures by it, so two proxies on one DDS domain never take over each other's structure,
and a recording never holds two keys under one label (epoch numbers restart with every proxy;
identifiers do not). It is 64 bits from the OS entropy source (:mod:`secrets`), drawn for every
epoch, also when the key itself comes from a seed: it is not key material and carries nothing
about the key or the seed.
"""

from __future__ import annotations

import logging
import secrets
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_plant.errors import UnknownInstanceError  # defined with the project's other errors
from mpc_privacy_plant.mechanisms.keys import KeyGenerationError

Array = NDArray[np.float64]

__all__ = ["KEEP_EPOCHS", "KEEP_INSTANCES", "KEEP_KEY_IDS", "EpochBook", "KeyIdentity", "UnknownInstanceError",
           "new_key_id"]

log = logging.getLogger(__name__)

#: How many past key epochs (and issued instances) the proxy keeps for late answers.
KEEP_EPOCHS = 4
KEEP_INSTANCES = 64
#: How many keys :meth:`EpochBook.fresh` draws before it gives up on a key never seen before.
KEY_TRIES = 16
#: How many of its latest key identifiers a book remembers, to tell its own late answers from
#: answers to another proxy (:meth:`EpochBook.owns`). 8 bytes each.
KEEP_KEY_IDS = 4096


def new_key_id(exclude: Mapping[int, object] | set[int] | frozenset[int] = frozenset()) -> int:
    """A fresh key identifier: 64 bits from the OS entropy source, never 0, not in ``exclude``.

    Drawn with :func:`secrets.randbits` (never from a key seed): two proxies, or one proxy before
    and after a restart, share an identifier with probability 2⁻⁶⁴ per pair of keys.
    """
    while True:
        key_id = secrets.randbits(64)
        if key_id != 0 and key_id not in exclude:
            return key_id


class _Digestible(Protocol):
    def digest(self) -> bytes: ...


E = TypeVar("E")
K = TypeVar("K", bound=_Digestible)


class EpochBook(Mapping[int, E]):
    """The proxy's key epochs: a read-only mapping epoch id → entry ``E`` (oldest first).

    ``name`` labels the debug log; ``rekey_every`` (``None`` = never) is the number of
    instances an epoch serves before :meth:`due` asks for a new one. ``rekey_seconds`` lists the
    wall time of every :meth:`start`. Entries hold key material: the book never logs them (key
    identifiers are public and may be logged).
    """

    def __init__(self, name: str, rekey_every: int | None) -> None:
        self.name = name
        self.rekey_every = rekey_every
        self.rekey_seconds: list[float] = []
        self._entries: OrderedDict[int, E] = OrderedDict()
        self._issued: OrderedDict[int, tuple[int, int, Array]] = OrderedDict()  # k -> (epoch, key id, x)
        self._digests: set[bytes] = set()
        self._key_ids: OrderedDict[int, int] = OrderedDict()  # key id -> epoch, the latest KEEP_KEY_IDS
        self._epoch_ids: dict[int, int] = {}  # epoch -> key id, for the kept epochs
        self._since_rekey = 0
        self._next_epoch = 0

    # -- Mapping ----------------------------------------------------------------------
    def __getitem__(self, epoch: int) -> E:
        return self._entries[epoch]

    def __iter__(self) -> Iterator[int]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"<EpochBook {self.name} epochs={list(self._entries)} (entries hidden)>"

    # -- epochs -----------------------------------------------------------------------
    def start(self, build: Callable[[int, int], E]) -> E:
        """Open the next epoch: ``build(epoch, key_id)`` draws its key and derives its entry.

        ``key_id`` is a fresh identifier of :func:`new_key_id` (unlike every identifier this book
        has issued). The entry becomes :attr:`current`, the oldest epoch beyond
        :data:`KEEP_EPOCHS` is forgotten, the instance count of :meth:`due` restarts and the
        time taken is appended to :attr:`rekey_seconds`.
        """
        t0 = time.perf_counter()
        epoch = self._next_epoch
        self._next_epoch += 1
        key_id = new_key_id(self._key_ids)
        entry = build(epoch, key_id)
        self._entries[epoch] = entry
        self._epoch_ids[epoch] = key_id
        self._key_ids[key_id] = epoch
        while len(self._entries) > KEEP_EPOCHS:
            old, _ = self._entries.popitem(last=False)
            self._epoch_ids.pop(old, None)
        while len(self._key_ids) > KEEP_KEY_IDS:
            self._key_ids.popitem(last=False)
        self._since_rekey = 0
        self.rekey_seconds.append(time.perf_counter() - t0)
        log.debug("%s: key epoch %d started (key id %016x)", self.name, epoch, key_id)
        return entry

    @property
    def epoch(self) -> int:
        """The current key epoch id."""
        return next(reversed(self._entries))

    @property
    def current(self) -> E:
        """The current epoch's entry."""
        return self._entries[self.epoch]

    @property
    def key_id(self) -> int:
        """The public identifier of the current epoch's key (never 0)."""
        return self._epoch_ids[self.epoch]

    def key_id_of(self, epoch: int) -> int:
        """The key identifier of a kept epoch (KeyError when the epoch was forgotten)."""
        return self._epoch_ids[int(epoch)]

    def owns(self, key_id: int) -> bool:
        """True when this book issued ``key_id`` (one of its latest :data:`KEEP_KEY_IDS` epochs)."""
        return int(key_id) in self._key_ids

    def is_kept(self, key_id: int) -> bool:
        """True when ``key_id`` belongs to an epoch this book still keeps (answers can be mapped back)."""
        epoch = self._key_ids.get(int(key_id))
        return epoch is not None and epoch in self._entries

    def fresh(self, draw: Callable[[], K], *, repeatable: bool = False) -> K:
        """A key from ``draw()`` whose digest differs from every key this book has accepted.

        ``repeatable=True`` accepts a repeat (a mechanism with nothing random to renew).
        Raises :class:`KeyGenerationError` after :data:`KEY_TRIES` repeats.
        """
        for _ in range(KEY_TRIES):
            key = draw()
            digest = key.digest()
            if digest not in self._digests or repeatable:
                self._digests.add(digest)
                return key
        raise KeyGenerationError("could not draw a key that differs from every earlier key")

    # -- instances --------------------------------------------------------------------
    def due(self) -> bool:
        """True when the current epoch has served ``rekey_every`` instances."""
        return self.rekey_every is not None and self._since_rekey >= self.rekey_every

    def issue(self, k: int, x: Array) -> E:
        """Record instance ``k`` for the state ``x`` ``(n,)`` (a copy) in the current epoch and
        return that epoch's entry; the oldest instance beyond :data:`KEEP_INSTANCES` is forgotten."""
        self._since_rekey += 1
        epoch = self.epoch
        self._issued[int(k)] = (epoch, self._epoch_ids[epoch], x.copy())
        while len(self._issued) > KEEP_INSTANCES:
            self._issued.popitem(last=False)
        return self._entries[epoch]

    def instance_key_id(self, k: int) -> int:
        """The key identifier instance ``k`` was issued under (also when its epoch has been discarded;
        UnknownInstanceError when ``k`` was never issued or is too old)."""
        record = self._issued.get(int(k))
        if record is None:
            raise UnknownInstanceError(f"instance {k} was not issued (or is too old)")
        return record[1]

    def lookup(self, k: int) -> tuple[E, Array]:
        """The epoch entry and the state ``x`` ``(n,)`` instance ``k`` was issued with.

        Raises :class:`UnknownInstanceError` when ``k`` was never issued, is too old, or its
        epoch has been forgotten.
        """
        record = self._issued.get(int(k))
        if record is None:
            raise UnknownInstanceError(f"instance {k} was not issued (or is too old)")
        epoch, _, x = record
        entry = self._entries.get(epoch)
        if entry is None:
            raise UnknownInstanceError(f"the key epoch of instance {k} has been discarded")
        return entry, x


class KeyIdentity:
    """The public key identifiers of a mechanism's epochs (mixed into the dense and separate
    mechanisms, which keep their epochs in ``self._epochs``)."""

    _epochs: EpochBook[Any]

    @property
    def key_id(self) -> int:
        """The public identifier of the current epoch's key."""
        return self._epochs.key_id

    def owns(self, key_id: int) -> bool:
        """True when this mechanism issued the key identifier ``key_id`` (see :meth:`EpochBook.owns`)."""
        return self._epochs.owns(key_id)

    def key_id_of(self, instance_index: int) -> int:
        """The key identifier instance ``instance_index`` was issued under (UnknownInstanceError)."""
        return self._epochs.instance_key_id(instance_index)
