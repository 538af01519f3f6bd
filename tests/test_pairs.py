"""Joining perception(t), action(t), perception(t+1), satisfaction(t+1) by seq."""

from __future__ import annotations

import itertools

from mdb.messages import Action, Perception, Satisfaction
from services.memory.pairs import Joiner


def P(seq):
    return Perception(seq=seq, stamp=float(seq), sensors={"d": float(seq)})


def A(seq):
    return Action(seq=seq, stamp=float(seq), actuators={"w": float(seq)})


def S(seq):
    return Satisfaction(seq=seq, value=seq / 100, motivation="play")


def collect(**kw):
    out = []
    return Joiner(lambda pair, sat: out.append((pair.seq, sat, pair.before.seq, pair.action.seq,
                                                  pair.after.seq, pair.satisfaction.seq if sat else None)),
                  **kw), out


def test_parts_in_any_order_join_by_seq():
    parts = [("p", 0), ("a", 0), ("p", 1), ("s", 1), ("a", 1), ("p", 2), ("s", 2)]
    for order in itertools.permutations(parts):
        j, out = collect()
        for kind, seq in order:
            {"p": lambda s: j.add_perception(P(s)), "a": lambda s: j.add_action(A(s)),
             "s": lambda s: j.add_satisfaction(S(s))}[kind](seq)
        assert sorted(out) == [(0, False, 0, 0, 1, None), (0, True, 0, 0, 1, 1),
                               (1, False, 1, 1, 2, None), (1, True, 1, 1, 2, 2)]


def test_never_joined_across_a_gap():
    j, out = collect()
    j.add_perception(P(0))
    j.add_action(A(0))
    j.add_perception(P(2))  # perception 1 lost
    j.add_action(A(2))
    j.add_perception(P(3))
    assert [o[0] for o in out] == [2]


def test_late_and_missing_parts_time_out_and_are_counted():
    now = [0.0]
    j, out = collect(timeout_s=1.0, clock=lambda: now[0])
    j.add_perception(P(0))          # its action never comes
    j.add_perception(P(1))
    j.add_action(A(1))
    j.add_perception(P(2))          # pair 1 done, its satisfaction never comes
    j.add_action(A(2))
    j.add_action(A(3))              # perception 3 never comes
    j.add_perception(P(4))
    now[0] = 2.0
    j.expire()
    assert out == [(1, False, 1, 1, 2, None)]
    assert j.dropped["missing_action"] == 1
    assert j.dropped["missing_satisfaction"] == 1
    assert j.dropped["missing_next_perception"] == 1     # 2 -> 3
    assert j.dropped["missing_perception"] == 1          # slot 3 had only its action
    assert not j.slots


def test_duplicates_are_counted_not_joined_twice():
    j, out = collect()
    j.add_perception(P(0))
    j.add_action(A(0))
    j.add_perception(P(1))
    j.add_perception(P(1))
    j.add_action(A(0))
    assert len(out) == 1 and j.dropped["duplicate_perception"] == 1 and j.dropped["duplicate_action"] == 1


def test_a_robot_starting_over_resets_the_joiner():
    j, out = collect(max_pending=10)
    for s in range(500, 503):
        j.add_perception(P(s))
        j.add_action(A(s))
    j.add_perception(P(0))
    j.add_action(A(0))
    j.add_perception(P(1))
    assert j.dropped["seq_reset"] == 1 and out[-1][0] == 0
