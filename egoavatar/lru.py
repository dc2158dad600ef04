"""One least-recently-used cache: loaded avatars per stage process, direct-call session states per servicer."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Any

_MISSING = object()


class LRU:
    """The ``size`` most recently used entries (reading or writing one uses it); thread-safe. ``get_or_load`` runs
    a missing entry's loader outside the lock, so a slow load does not block readers of other entries."""

    def __init__(self, size: int):
        self.size = size
        self._items: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, default: Any = None) -> Any:
        with self._lock:
            if key not in self._items:
                return default
            self._items.move_to_end(key)
            return self._items[key]

    def put(self, key: Hashable, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def get_or_load(self, key: Hashable, load: Callable[[Hashable], Any]) -> Any:
        value = self.get(key, _MISSING)
        if value is _MISSING:
            value = load(key)
            self.put(key, value)
        return value

    def __getitem__(self, key: Hashable) -> Any:
        value = self.get(key, _MISSING)
        if value is _MISSING:
            raise KeyError(key)
        return value

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[Hashable]:
        """Keys, least recently used first."""
        with self._lock:
            return iter(list(self._items))
