"""A run's fingerprint: a running SHA-256 over records, so that two runs can be compared
exactly (the same digest: the same records, bit for bit) without keeping them all."""

from __future__ import annotations

import hashlib
from collections import deque
from typing import Any

import msgpack


class Digest:
    def __init__(self, keep: int = 20) -> None:
        self._hash = hashlib.sha256()
        self.count = 0
        self.last: deque[Any] = deque(maxlen=keep)

    def add(self, record: Any) -> None:
        """One record (MessagePack-able: numbers, strings, lists, maps)."""
        self._hash.update(msgpack.packb(record, use_bin_type=True))
        self.count += 1
        self.last.append(record)

    def summary(self) -> dict[str, Any]:
        return {"count": self.count, "sha256": self._hash.hexdigest(), "last": list(self.last)}
