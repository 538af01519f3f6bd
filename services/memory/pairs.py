"""Action-perception pairs: perception(t), action(t), perception(t+1), satisfaction(t+1),
joined strictly by seq.

Parts arrive on three keys in any order. A pair is emitted once all its parts are there;
parts that wait longer than ``timeout_s`` (or fall more than ``max_pending`` seqs behind
the newest) are dropped and counted by what was missing. Nothing is ever joined across a
gap: t+1 means exactly ``seq + 1``. The satisfaction part is optional per model kind, so
world and internal samples are emitted as soon as their three parts are in, and the
satisfaction sample when its satisfaction arrives.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from mdb.messages import Action, Perception, Satisfaction


@dataclass
class Pair:
    seq: int                       # t
    before: Perception             # perception at t
    action: Action                 # action at t
    after: Perception              # perception at t+1
    satisfaction: Satisfaction | None = None  # satisfaction at t+1


@dataclass
class _Slot:
    created: float
    perception: Perception | None = None
    action: Action | None = None
    satisfaction: Satisfaction | None = None
    emitted_pair: bool = False
    emitted_satisfaction: bool = False


@dataclass
class Joiner:
    """Feed parts in; ``on_pair(pair, with_satisfaction)`` gets each completed pair."""

    on_pair: Callable[[Pair, bool], None]
    timeout_s: float = 5.0
    max_pending: int = 200
    clock: Callable[[], float] = time.monotonic
    slots: dict[int, _Slot] = field(default_factory=dict)
    dropped: Counter = field(default_factory=Counter)
    newest: int = -1

    def _slot(self, seq: int) -> _Slot:
        if seq < self.newest - 10 * self.max_pending:
            # The robot started again from 0 (a new run): forget the old seqs.
            self.dropped["seq_reset"] += 1
            self.slots.clear()
            self.newest = -1
        self.newest = max(self.newest, seq)
        slot = self.slots.get(seq)
        if slot is None:
            slot = self.slots[seq] = _Slot(self.clock())
        return slot

    def add_perception(self, p: Perception) -> None:
        slot = self._slot(p.seq)
        if slot.perception is not None:
            self.dropped["duplicate_perception"] += 1
            return
        slot.perception = p
        self._try(p.seq - 1)
        self._try(p.seq)

    def add_action(self, a: Action) -> None:
        slot = self._slot(a.seq)
        if slot.action is not None:
            self.dropped["duplicate_action"] += 1
            return
        slot.action = a
        self._try(a.seq)

    def add_satisfaction(self, s: Satisfaction) -> None:
        slot = self._slot(s.seq)
        if slot.satisfaction is not None:
            self.dropped["duplicate_satisfaction"] += 1
            return
        slot.satisfaction = s
        self._try(s.seq - 1)

    def _try(self, t: int) -> None:
        now_slot, next_slot = self.slots.get(t), self.slots.get(t + 1)
        if now_slot is None or next_slot is None:
            return
        if now_slot.perception is None or now_slot.action is None or next_slot.perception is None:
            return
        pair = Pair(t, now_slot.perception, now_slot.action, next_slot.perception, next_slot.satisfaction)
        if not now_slot.emitted_pair:
            now_slot.emitted_pair = True
            self.on_pair(pair, False)
        if next_slot.satisfaction is not None and not now_slot.emitted_satisfaction:
            now_slot.emitted_satisfaction = True
            self.on_pair(pair, True)

    def expire(self) -> None:
        """Drop slots that waited too long, counting what they were missing."""
        now = self.clock()
        for seq in sorted(self.slots):
            slot = self.slots[seq]
            old = now - slot.created > self.timeout_s or seq < self.newest - self.max_pending
            if not old:
                continue
            done = slot.emitted_pair and slot.emitted_satisfaction
            if not done and seq + 1 <= self.newest:
                nxt = self.slots.get(seq + 1)
                if slot.perception is None:
                    self.dropped["missing_perception"] += 1
                elif slot.action is None:
                    self.dropped["missing_action"] += 1
                elif nxt is None or nxt.perception is None:
                    self.dropped["missing_next_perception"] += 1
                elif not slot.emitted_satisfaction:
                    self.dropped["missing_satisfaction"] += 1
            # Keep the slot t+1 needs as its "before" only while it is young.
            del self.slots[seq]
