"""Lockstep migration: migrants are held until the island's next version starts, which
waits for every live sibling's migrants of the version the island finished last."""

from __future__ import annotations

import numpy as np

from mdb.genome import Genome
from mdb.messages import Migrants
from services.evolver.exchange import HELD, LockstepExchange

G = Genome.from_vector([2, 1], np.zeros(3))


def migrants(worker: str, version: int, n: int = 1, generation: int = 5) -> Migrants:
    return Migrants(model="b_x", worker=worker, generation=generation, genomes=[G] * n, fitness=[0.1] * n,
                    stm_version=version)


def test_a_first_version_waits_for_nobody():
    x = LockstepExchange(migrate_every=10)
    assert x.waiting_for({"a", "b"}) == []
    assert x.take() == []


def test_the_next_version_waits_for_each_sibling_to_finish_the_last_one():
    x = LockstepExchange(migrate_every=10)
    x.sent(version=1, generation=5, with_genomes=False)
    assert x.waiting_for({"a", "b"}) == ["a", "b"]
    x.receive(migrants("b", 1))
    assert x.waiting_for({"a", "b"}) == ["a"]
    x.receive(migrants("a", 2))          # a sibling ahead is done with the version too
    assert x.waiting_for({"a", "b"}) == []


def test_taken_in_version_and_worker_order_and_newer_ones_held_for_later():
    x = LockstepExchange(migrate_every=10)
    for m in (migrants("b", 2), migrants("a", 3), migrants("a", 2), migrants("b", 1)):
        x.receive(m)
    x.sent(version=2, generation=10, with_genomes=True)
    assert [(m.stm_version, m.worker) for m in x.take()] == [(1, "b"), (2, "a"), (2, "b")]
    assert [(m.stm_version, m.worker) for m in x.inbox] == [(3, "a")]
    assert x.take() == []                # each taken in once
    x.sent(version=3, generation=15, with_genomes=False)
    assert [(m.stm_version, m.worker) for m in x.take()] == [(3, "a")]


def test_genomes_go_out_every_migrate_every_generations_and_done_markers_in_between():
    x = LockstepExchange(migrate_every=10)
    dues = []
    for version in range(1, 7):          # 5 generations a version
        generation = 5 * version
        due = x.due(generation)
        dues.append(due)
        x.sent(version, generation, due)
    assert dues == [False, True, False, True, False, True]
    assert x.finished == 6


def test_a_sibling_that_left_is_not_waited_for():
    x = LockstepExchange(migrate_every=10)
    x.receive(migrants("a", 1))
    x.sent(version=2, generation=10, with_genomes=True)
    assert x.waiting_for({"a"}) == ["a"]
    x.sibling_left("a")
    assert x.waiting_for(set()) == []
    assert [m.worker for m in x.take()] == ["a"]   # what it sent before it left still counts


def test_the_inbox_is_bounded():
    x = LockstepExchange(migrate_every=10)
    for v in range(HELD + 10):
        x.receive(migrants("intruder", 10**6 + v, n=0))
    assert len(x.inbox) == HELD
