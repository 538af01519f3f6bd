"""The behaviour's lockstep barrier: what iteration ``seq`` waits for, by name."""

from __future__ import annotations

from mdb.messages import StmIngested
from services.behavior.barrier import KEEP, LockstepBarrier


def _ingested(seq: int, version: int) -> StmIngested:
    return StmIngested(seq=seq, versions={"w": version}, sizes={"w": 5})


def test_an_iteration_waits_for_the_memory_the_snapshot_and_every_live_island():
    b = LockstepBarrier(["w"])
    assert "memory: iteration 3" in b.missing(3)[0]
    b.island_joined("w", "e1")
    b.on_ingested(_ingested(3, 7))
    assert b.missing(3) == ["memory: snapshot of w v7 not yet fetched", "evolver w/e1: no best on STM v7 yet"]
    b.on_snapshot("w", 7)
    b.on_best("w", "e1", 7)
    assert b.missing(3) == []
    b.island_joined("w", "e2")
    assert b.missing(3) == ["evolver w/e2: no best on STM v7 yet"]
    b.island_left("w", "e2")     # a worker that stops is not waited for
    assert b.missing(3) == []


def test_evolved_selection_also_waits_for_the_satisfaction_of_the_iteration():
    b = LockstepBarrier(["w"], needs_satisfaction=True)
    b.on_ingested(_ingested(3, 7))
    b.on_snapshot("w", 7)
    assert b.missing(3) == ["dms: satisfaction of iteration 3 not yet received"]
    b.on_satisfaction(2)
    assert b.missing(3) == ["dms: satisfaction of iteration 3 not yet received"]
    b.on_satisfaction(3)
    assert b.missing(3) == []
    for seq in range(4, 4 + 2 * KEEP):    # bounded memory of what was received
        b.on_satisfaction(seq)
    assert len(b.satisfied) == KEEP and max(b.satisfied) == 3 + 2 * KEEP
    direct = LockstepBarrier(["w"])     # direct selection does not wait for it
    direct.on_ingested(_ingested(3, 7))
    direct.on_snapshot("w", 7)
    assert direct.missing(3) == []


def test_evolved_selection_waits_for_every_live_controller_island_on_the_newest_context():
    b = LockstepBarrier(["w"], needs_satisfaction=True, behavior="b_turn")
    b.on_ingested(_ingested(3, 7))
    b.on_snapshot("w", 7)
    b.on_satisfaction(3)
    b.island_joined("b_turn", "c1")
    assert b.missing(3) == []                 # no context sent yet: nothing to wait for
    b.on_round(1)
    assert b.missing(3) == ["evolver b_turn/c1: no controller on context 1 yet"]
    b.on_best("b_turn", "c1", 1)
    assert b.missing(3) == []
    b.island_joined("b_turn", "c2")           # a second island, on another machine
    b.on_round(2)
    assert b.missing(3) == ["evolver b_turn/c1: no controller on context 2 yet",
                            "evolver b_turn/c2: no controller on context 2 yet"]
    b.on_best("b_turn", "c1", 2)
    b.island_left("b_turn", "c2")             # one that stops is not waited for
    assert b.missing(3) == []


def test_following_skills_waits_for_the_motivation_of_the_iteration():
    b = LockstepBarrier(["w"], needs_motivation=True)
    b.on_ingested(_ingested(3, 7))
    b.on_snapshot("w", 7)
    assert b.missing(3) == ["dms: motivation of iteration 3 not yet received"]
    b.on_motivation(2)
    assert b.missing(3) == ["dms: motivation of iteration 3 not yet received"]
    b.on_motivation(3)
    assert b.missing(3) == []
    for seq in range(4, 4 + 2 * KEEP):    # bounded memory of what was received
        b.on_motivation(seq)
    assert len(b.motivated) == KEEP
