"""STM replacement strategies: FIFO, saliency, coverage and spread, on streams where they must differ."""

from __future__ import annotations

import numpy as np
import pytest

from services.memory.stm import Stm, StmConfig


def flood_with_rare(stm: Stm, rare_every: int = 0, n: int = 200, seed: int = 0) -> list[int]:
    """A stream of near-identical samples with one rare sample first; the iterations at
    which the rare sample is still in the STM."""
    rng = np.random.default_rng(seed)
    stm.add(np.array([0.9, -0.9, 0.8]), -0.9, t=0)          # the rare one
    alive = []
    for t in range(1, n):
        x = np.array([0.0, 0.0, 0.0]) + rng.normal(0, 0.01, 3)
        stm.add(x, 0.0 + rng.normal(0, 0.01), t=t)
        if (np.abs(stm.snapshot().inputs - [0.9, -0.9, 0.8]) < 1e-6).all(axis=1).any():
            alive.append(t)
    return alive


def test_fifo_keeps_the_newest_in_order():
    stm = Stm(StmConfig(capacity=3, strategy="fifo"), 1)
    for t in range(5):
        assert stm.add(np.array([t]), float(t), t)
    snap = stm.snapshot()
    assert snap.inputs[:, 0].tolist() == [2, 3, 4] and snap.version == 5


def test_under_saliency_a_rare_sample_survives_a_flood_far_longer_than_under_fifo():
    fifo = flood_with_rare(Stm(StmConfig(capacity=20, strategy="fifo"), 3))
    salient = flood_with_rare(Stm(StmConfig(capacity=20, strategy="saliency"), 3))
    assert max(fifo) == 19                 # pushed out after exactly one capacity
    assert len(salient) == 199             # still there after the whole flood
    assert len(salient) > 5 * len(fifo)


def test_saliency_keeps_what_the_current_model_predicts_badly():
    stm = Stm(StmConfig(capacity=10, strategy="saliency", w_distance=0.0, w_relevance=0.0, w_age=0.0), 1)
    stm.predictor = lambda x: np.zeros(len(x))         # predicts 0 everywhere
    for t in range(10):
        stm.add(np.array([t / 10]), 0.0, t)             # all well predicted
    stm.add(np.array([0.5]), 1.0, 10)                   # badly predicted: replaces one
    assert 1.0 in stm.snapshot().targets[:, 0]
    stm.add(np.array([0.5]), 0.0, 11)                   # another well-predicted one
    assert 1.0 in stm.snapshot().targets[:, 0]


def test_age_makes_old_samples_give_way():
    stm = Stm(StmConfig(capacity=5, strategy="saliency", w_distance=0.0, w_complexity=0.0,
                        w_relevance=0.0, w_age=1.0), 1)
    for t in range(5):
        stm.add(np.array([0.0]), 0.0, t)
    stm.add(np.array([0.0]), 0.0, 100)
    assert sorted(stm.times().tolist()) == [1, 2, 3, 4, 100]


def test_under_coverage_a_rare_sample_survives_a_flood_and_the_flood_keeps_its_newest():
    stm = Stm(StmConfig(capacity=20, strategy="coverage"), 3)
    alive = flood_with_rare(stm)
    assert len(alive) == 199                         # never the nearest to a flood sample
    assert stm.times().max() == 199                  # every new sample goes in


def test_coverage_refreshes_the_nearest_region_and_leaves_the_others():
    stm = Stm(StmConfig(capacity=3, strategy="coverage"), 1)
    for t, x in enumerate([-1.0, 0.0, 1.0]):
        stm.add(np.array([x]), 0.0, t)
    assert stm.add(np.array([0.9]), 5.0, 3)          # the target near 1 changed
    snap = stm.snapshot()
    assert snap.inputs[:, 0].tolist() == pytest.approx([-1.0, 0.0, 0.9])
    assert snap.targets[:, 0].tolist() == [0.0, 0.0, 5.0] and snap.version == 4


def _creep(strategy: str) -> tuple[list[float], int]:
    """Five samples spread over [-1, 1], then a stream creeping from the left edge to the
    centre, each new sample next to the last (the robot turning the ball back to centre)."""
    stm = Stm(StmConfig(capacity=5, strategy=strategy), 1)
    for t, x in enumerate([-1.0, -0.5, 0.0, 0.5, 1.0]):
        stm.add(np.array([x]), 0.0, t)
    stored = sum(stm.add(np.array([x]), 0.0, t) for t, x in enumerate(np.linspace(-0.9, -0.1, 9), start=5))
    return sorted(stm.snapshot().inputs[:, 0].tolist()), stored


def test_coverage_lets_a_creeping_stream_erode_the_edge_and_spread_keeps_it():
    kept, stored = _creep("coverage")
    assert min(kept) > -0.7 and stored == 9              # every sample went in; the left edge is gone
    kept, _ = _creep("spread")
    assert kept == pytest.approx([-1.0, -0.5, 0.0, 0.5, 1.0])


def test_spread_takes_a_sample_where_it_adds_coverage_and_thins_the_densest_region():
    stm = Stm(StmConfig(capacity=4, strategy="spread"), 1)
    for t, x in enumerate([-1.0, 0.4, 0.5, 1.0]):
        stm.add(np.array([x]), float(t), t)
    assert stm.add(np.array([-0.2]), 9.0, 4)             # a gap: of 0.4 / 0.5, 0.5 (nearer to 1) goes
    snap = stm.snapshot()
    assert sorted(snap.inputs[:, 0].tolist()) == pytest.approx([-1.0, -0.2, 0.4, 1.0])
    assert snap.targets[snap.inputs[:, 0] == np.float32(-0.2), 0].tolist() == [9.0]
    assert not stm.add(np.array([0.45]), 7.0, 5)         # next to 0.4, it adds nothing: refused
    assert stm.version == 5


def test_a_spread_stm_too_large_to_compare_every_pair_is_refused():
    with pytest.raises(ValueError, match="capacity: a spread STM holds at most 2000 samples, got 5000"):
        StmConfig(capacity=5000, strategy="spread")


def test_spread_replaces_the_older_of_two_copies():
    stm = Stm(StmConfig(capacity=2, strategy="spread"), 1)
    stm.add(np.array([0.0]), 1.0, 0)
    stm.add(np.array([5.0]), 0.0, 1)
    assert stm.add(np.array([0.0]), 2.0, 2)              # a tie: the stored copy is older
    assert sorted(stm.snapshot().targets[:, 0].tolist()) == [0.0, 2.0]


@pytest.mark.parametrize("x, y, message", [
    (np.zeros(2), 0.0, "inputs: 2 values, this STM holds 3"),
    (np.array([0.0, np.nan, 0.0]), 0.0, "NaN or infinity"),
    (np.zeros(3), float("inf"), "NaN or infinity"),
])
def test_bad_samples_are_refused_and_nothing_changes(x, y, message):
    stm = Stm(StmConfig(capacity=4), 3)
    with pytest.raises(ValueError, match=message):
        stm.add(x, y, 0)
    assert stm.size == 0 and stm.version == 0


@pytest.mark.parametrize("strategy", ["fifo", "saliency", "coverage", "spread"])
def test_state_round_trip(strategy):
    a = Stm(StmConfig(capacity=6, strategy=strategy), 2)
    rng = np.random.default_rng(1)
    for t in range(9):
        a.add(rng.normal(size=2), float(rng.normal()), t)
    b = Stm(StmConfig(capacity=6, strategy=strategy), 2)
    b.restore(a.state())
    sa, sb = a.snapshot(), b.snapshot()
    assert sa.version == sb.version
    np.testing.assert_array_equal(sa.inputs, sb.inputs)
    np.testing.assert_array_equal(sa.targets, sb.targets)
    a.add(np.zeros(2), 0.0, 9)
    b.add(np.zeros(2), 0.0, 9)
    np.testing.assert_array_equal(a.snapshot().inputs, b.snapshot().inputs)


def test_incremental_distances_match_a_full_recomputation():
    stm = Stm(StmConfig(capacity=12, strategy="saliency"), 2)
    rng = np.random.default_rng(5)
    for t in range(60):
        stm.add(rng.normal(size=2), float(rng.normal()), t)
    n = stm.size
    joint = np.concatenate([stm._x[:n], stm._y[:n]], axis=1).astype(np.float64)
    full = np.sqrt(((joint[:, None] - joint[None]) ** 2).sum(-1))
    np.testing.assert_allclose(stm._dist[:n, :n], full, atol=1e-9)


@pytest.mark.parametrize("strategy", ["fifo", "saliency", "coverage", "spread"])
def test_a_per_context_stm_starts_over_when_the_motivation_changes(strategy):
    stm = Stm(StmConfig(capacity=5, strategy=strategy, per_context=True), 2)
    rng = np.random.default_rng(2)
    for t in range(8):
        stm.add(rng.normal(size=2), 0.5, t, context="play")
    before = stm.version
    assert stm.add(np.array([0.3, -0.3]), -1.0, 8, context="energy")
    snap = stm.snapshot()
    assert snap.targets[:, 0].tolist() == [-1.0] and snap.version == before + 1 and stm.context == "energy"
    for t in range(9, 20):
        stm.add(rng.normal(size=2), -1.0, t, context="energy")
    assert (stm.snapshot().targets == -1.0).all() and stm.size >= 2   # only the new motivation's samples
    restored = Stm(StmConfig(capacity=5, strategy=strategy, per_context=True), 2)
    restored.restore(stm.state())
    restored.add(np.zeros(2), 0.5, 20, context="energy")   # same context after a restart: kept
    assert restored.size >= 2
    if strategy == "saliency":
        n = stm.size
        joint = np.concatenate([stm._x[:n], stm._y[:n]], axis=1).astype(np.float64)
        np.testing.assert_allclose(stm._dist[:n, :n], np.sqrt(((joint[:, None] - joint[None]) ** 2).sum(-1)),
                                   atol=1e-6)


@pytest.mark.parametrize("strategy", ["fifo", "saliency", "coverage", "spread"])
def test_a_resuming_stm_takes_a_motivation_up_where_it_left_it(strategy):
    conf = StmConfig(capacity=5, strategy=strategy, per_context=True, resume_context=True)
    stm = Stm(conf, 2)
    rng = np.random.default_rng(4)
    for t in range(8):
        stm.add(rng.normal(size=2), 0.5, t, context="play")
    play = stm.snapshot()
    stm.add(np.array([0.3, -0.3]), -1.0, 8, context="energy")       # a motivation not met before: empty
    assert stm.snapshot().targets[:, 0].tolist() == [-1.0]
    stm.add(np.array([0.1, 0.1]), -1.0, 9, context="energy")
    # The journal keeps the left motivation's samples: a restart between the two resumes too.
    again = Stm(conf, 2)
    again.restore(stm.state())
    for s in (stm, again):
        version = s.version
        # Spread and saliency may not keep the sample, but the content changed either way:
        # a new version, which the memory must announce (else a lockstep run stalls on it).
        assert s.add(np.array([0.9, 0.9]), 0.7, 10, context="play")
        snap = s.snapshot()
        assert s.version == version + 1 and s.context == "play"
        old = {r.tobytes() for r in np.hstack([play.inputs, play.targets])}
        rows = [r.tobytes() for r in np.hstack([snap.inputs, snap.targets])]
        # Play's samples are back (one of them may have made room for the new sample).
        assert sum(r in old for r in rows) >= min(len(old), conf.capacity - 1)
        assert (snap.targets != -1.0).all()
        s.add(np.array([0.2, 0.2]), -1.0, 11, context="energy")       # and energy's two come back
        assert sorted(s.snapshot().targets[:, 0].tolist()) == [-1.0, -1.0, -1.0]
        if strategy == "saliency":
            n = s.size
            joint = np.concatenate([s._x[:n], s._y[:n]], axis=1).astype(np.float64)
            np.testing.assert_allclose(s._dist[:n, :n], np.sqrt(((joint[:, None] - joint[None]) ** 2).sum(-1)),
                                       atol=1e-6)


def test_resume_context_needs_per_context():
    with pytest.raises(ValueError, match="resume_context: needs per_context"):
        StmConfig(resume_context=True)


def test_a_plain_stm_keeps_the_samples_of_every_motivation():
    stm = Stm(StmConfig(capacity=5), 1)
    stm.add(np.array([0.1]), 0.5, 0, context="play")
    stm.add(np.array([0.2]), -1.0, 1, context="energy")
    assert stm.size == 2
