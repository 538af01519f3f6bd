"""The in-process bus, the competence metric's arithmetic, and the lab's stall report."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from mdb.config import resolve_path
from mdb.deployment import load_deployment
from mdb.lab import InProcessRun
from mdb.genome import Genome
from mdb.lab.evaluation import (BEARING_DEG, DISTANCE_M, Reference, TrueSatisfaction, frozen_controller, held_from,
                                placements)
from mdb.localbus import BusStalled, LocalBus
from mdb.transport import Reply
from services.dms.core import DmsConfig, satisfaction
from tests.test_behavior_logic import ACTIONS, DIVISION, models_misled_by_the_distance, perception, perfect_models


def test_local_bus_delivers_in_publication_order_to_every_matching_subscriber():
    bus = LocalBus()
    a, b = bus.transport(), bus.transport()
    got: list[tuple[str, str, bytes]] = []
    a.subscribe("mdb/aibo/**", lambda k, p: got.append(("a", k, p)))
    b.subscribe("mdb/aibo/models/*/best/*", lambda k, p: got.append(("b", k, p)))
    pub = b.publisher("mdb/aibo/models/w/best/x", reliable=True, express=False)
    pub.put(b"1")
    a.publisher("mdb/aibo/action", reliable=True, express=False).put(b"2")
    pub.put(b"3")
    assert got == [("a", "mdb/aibo/models/w/best/x", b"1"), ("b", "mdb/aibo/models/w/best/x", b"1"),
                   ("a", "mdb/aibo/action", b"2"),
                   ("a", "mdb/aibo/models/w/best/x", b"3"), ("b", "mdb/aibo/models/w/best/x", b"3")]
    a.close()
    pub.put(b"4")
    assert got[-1] == ("b", "mdb/aibo/models/w/best/x", b"4")   # a's subscription went with it


def test_local_bus_queries_carry_parameters_and_collect_every_reply():
    bus = LocalBus()
    t = bus.transport()

    def answer(query):
        query.reply(query.request.key, repr(sorted(query.request.parameters.items())).encode())
        query.finish()

    t.queryable("mdb/aibo/ltm/*", answer)
    (reply,) = list(t.get("mdb/aibo/ltm/w?limit=3;model=w", timeout=1.0))
    assert isinstance(reply, Reply) and reply.payload == b"[('limit', '3'), ('model', 'w')]"
    assert list(t.get("mdb/aibo/stm/w", timeout=1.0)) == []


def test_local_bus_liveliness_reports_joins_history_and_leaves():
    bus = LocalBus()
    a, b = bus.transport(), bus.transport()
    early = a.declare_token("mdb/aibo/alive/evolver/e1")
    seen: list[tuple[str, bool]] = []
    b.subscribe_liveliness("mdb/aibo/alive/evolver/*", lambda k, j: seen.append((k, j)), history=True)
    late = a.declare_token("mdb/aibo/alive/evolver/e2")
    a.declare_token("mdb/aibo/alive/memory/m")
    early.undeclare()
    assert seen == [("mdb/aibo/alive/evolver/e1", True), ("mdb/aibo/alive/evolver/e2", True),
                    ("mdb/aibo/alive/evolver/e1", False)]
    late.undeclare()
    assert seen[-1] == ("mdb/aibo/alive/evolver/e2", False)


def test_local_bus_timers_fire_in_time_order_on_the_manual_clock():
    bus = LocalBus()
    fired: list[tuple[str, float]] = []
    bus.every(0.3, lambda: fired.append(("slow", bus.clock.monotonic())))
    bus.every(0.2, lambda: fired.append(("fast", bus.clock.monotonic())))
    bus.post(lambda: fired.append(("work", bus.clock.monotonic())))
    bus.advance(0.65)
    assert [(n, round(t, 2)) for n, t in fired] == [("work", 0.0), ("fast", 0.2), ("slow", 0.3), ("fast", 0.4),
                                                    ("slow", 0.6), ("fast", 0.6)]
    assert bus.clock.monotonic() == pytest.approx(0.65)


def test_run_until_says_when_the_bus_went_idle_before_the_condition():
    bus = LocalBus()
    state = {"n": 0}

    def tick():
        state["n"] += 1
        if state["n"] < 3:
            bus.post(tick)

    bus.post(tick)
    assert bus.run_until(lambda: state["n"] == 2) and state["n"] == 2
    assert not bus.run_until(lambda: state["n"] == 10) and state["n"] == 3


def test_placements_are_explicit_seeded_alternating_and_within_the_ranges():
    p = placements(1000, 22)
    assert p == placements(1000, 22) and p != placements(1001, 22)
    assert all(DISTANCE_M[0] <= x.distance <= DISTANCE_M[1] for x in p)
    assert all(math.radians(BEARING_DEG[0]) <= abs(x.bearing) <= math.radians(BEARING_DEG[1]) for x in p)
    assert [x.bearing > 0 for x in p[:4]] == [True, False, True, False]


def test_scores_are_zero_at_random_one_at_the_oracle_and_clipped():
    ref = Reference(placements=placements(0, 4), oracle=[5, 5, 5, 30], random=[25.0, 25.0, 25.0, 30.0])
    assert ref.scores([25, 5, 15, 12]) == [0.0, 1.0, 0.5, 0.0]   # last: no span, no credit
    assert ref.scores([30, 0, 5, 5])[:2] == [-0.25, 1.25]
    assert ref.scores([100, -100, 5, 5])[:2] == [-1.0, 1.5]


def test_baselines_are_scored_on_their_times_and_checked_against_their_bounds():
    ref = Reference(placements=placements(0, 2), oracle=[5, 5], random=[25.0, 25.0])
    b = ref.baselines_from({"straight": [25, 25], "wrong_sign": [25, 20], "proportional": [5, 6]})
    assert b["straight"] == {"competence": 0.0, "valid": True, "condition": "< 0.3"}
    assert b["wrong_sign"]["competence"] == pytest.approx(0.125) and not b["wrong_sign"]["valid"]
    assert b["proportional"]["competence"] == pytest.approx(0.975) and b["proportional"]["valid"]


@pytest.mark.parametrize("curve, expected", [
    ({5: 0.1, 10: 0.9, 20: 0.95}, (10, 10, False)),
    ({5: 0.9, 10: 0.5, 20: 0.85, 40: 0.81}, (20, 5, True)),    # fell back once: counted from 20
    ({5: 0.9, 10: 0.95, 20: 0.5}, (None, 5, True)),           # not held at the end: not competent
    ({5: 0.1, 10: 0.2}, (None, None, False)),
])
def test_competence_counts_only_when_it_holds_at_every_later_checkpoint(curve, expected):
    assert held_from(curve) == expected


def test_a_lockstep_run_names_the_service_it_waits_for():
    d = load_deployment(resolve_path("deploy/paper.toml"))
    without_memory = msgspec.structs.replace(d, process=[p for p in d.process if p.name != "memory"])
    with InProcessRun(without_memory, seed=0) as run, pytest.raises(BusStalled, match="memory"):
        run.step()


def test_the_behaviour_tallies_each_islands_bests_and_adoptions():
    with InProcessRun("deploy/paper.toml", seed=0) as run:
        run.run(12)
        islands = run.behavior.summary()["islands"]
        status = run.runtimes["behavior"].status().extra["islands"]
    assert {m: sorted(w) for m, w in islands.items()} == {
        "s_satisfaction": ["evolver-satisfaction"], "w_ball_angle": ["evolver-angle"],
        "w_ball_distance": ["evolver-distance"]}
    for workers in islands.values():
        for counts in workers.values():
            # In lockstep every island publishes a best per STM version; some are adopted.
            assert counts["bests"] > 0 and 0 < counts["adopted"] <= counts["bests"]
    # The status shows the tally as of the last decision.
    assert {m: set(w) for m, w in status.items()} == {m: set(w) for m, w in islands.items()}
    assert all(status[m][w]["bests"] <= islands[m][w]["bests"] for m in islands for w in islands[m])


def _evolved(name, conf):
    from mdb.lab.inprocess import replace_config

    if name != "behavior":
        return conf
    return replace_config(conf, selection="evolved", explore_iterations=4, evolve_every=2, controller__store_after=3)


def test_evolved_selection_hands_the_robot_to_shipped_controllers_deterministically(monkeypatch):
    """selection = "evolved" end to end (deploy/evolved.toml): the behaviour decides
    directly while it explores, then the controller its controller island evolved inside
    the behaviour's models drives through the gateway's reactive executor, with no command
    and no timeout per iteration (in lockstep a missing command would stall the lab); the
    same seed gives the same actions, also when the islands evolve one generation per slice
    instead of a whole context's generations in one (as on a loaded machine): the two
    controller islands' migrants are taken in between contexts, never between slices."""
    import services.evolver.service as evolver
    from mdb.lab.inprocess import replace_config

    def edit(name, conf):
        if name.startswith("evolver-behavior"):   # migrants due mid-context (5 generations each)
            return replace_config(conf, behaviors__island__migrate_every=3)
        return _evolved(name, conf)

    runs = []
    for chunk_s in (evolver.CHUNK_S, 0.0):
        monkeypatch.setattr(evolver, "CHUNK_S", chunk_s)
        with InProcessRun("deploy/evolved.toml", seed=3, edit=edit) as run:
            records = run.run(16)
            summary = run.behavior.summary()
            runs.append(([r.source for r in records], run.actions.summary()))
            # Every context the behaviour sent was evolved on by both controller islands, and
            # what was shipped came from them.
            islands = summary["islands"]["b_angular_speed"]
            assert set(islands) == {"evolver-behavior", "evolver-behavior-2"}
            for name, seen in islands.items():
                assert run.runtimes[name].counter("contexts") == summary["contexts"] >= 1
                assert run.runtimes[name].counter("bests") == seen["bests"]
                assert run.runtimes[name].counter("migrants_in") > 0     # the islands did exchange
            assert sum(seen["adopted"] for seen in islands.values()) == summary["behaviors_shipped"]
    sources, actions = runs[0]
    assert sources[:4] == ["command"] * 4            # exploring: direct decisions
    assert summary["behaviors_shipped"] >= 1
    driven = sources.index("behavior")
    assert set(sources[driven:]) == {"behavior"}     # once shipped, the controller drives
    assert summary["decisions"]["controller"] == len(sources) - driven
    assert runs[1] == runs[0]


def test_a_behaviour_that_served_a_motivation_is_stored_and_recalled_when_it_returns():
    """The LTM of behaviours through the real memory: the controller driving when the
    robot obtained its best mean satisfaction yet under play is stored; when a context of
    play comes after one of another motivation, the controller island recalls it into its
    population."""
    import msgspec

    from mdb import keys
    from mdb.messages import Satisfaction

    with InProcessRun("deploy/evolved.toml", seed=3, edit=_evolved) as run:
        run.run(16)
        b = run.behavior
        memory = run.service("memory").memory
        stored = memory.ltm.entries("b_angular_speed")
        assert stored and all(e.motivation == "play" for e in stored)
        assert b.summary()["behaviors_stored"] == len(stored)
        assert [e.fitness for e in stored] == sorted(e.fitness for e in stored)   # newest first, each better
        assert -stored[0].fitness == b.best_stored["play"]
        say = run.runtimes["observer"].publisher(keys.satisfaction(run.deployment.robot))
        say.put(Satisfaction(seq=10_001, value=0.0, motivation="play"))   # out of order
        say.put(Satisfaction(seq=10_000, value=0.0, motivation="energy"))
        run.bus.run_until_idle()
        # Taken at a decision, in seq order, not as they arrive.
        assert b.motivation == "play" and sorted(b.satisfactions)[-2:] == [10_000, 10_001]
        b._take_satisfactions(10_000)
        assert b.motivation == "energy"
        evolver = run.service("evolver-behavior")
        rt = run.runtimes["evolver-behavior"]
        key = keys.behavior_context(run.deployment.robot, "b_angular_speed")
        recalled = rt.counter("ltm_seeded.motivation")
        # What goes into the population at each recall (the generations that follow may
        # replace it there by a better trial of its own).
        seeded, seed = [], evolver.island.seed
        evolver.island.seed = lambda genomes: (seeded.extend(genomes), seed(genomes))[1]
        for motivation, more in (("energy", 0), ("play", min(len(stored), 3))):   # nothing stored under energy
            b._send_context()
            assert b.context.motivation == motivation
            run.bus.run_until_idle()
            assert evolver.context == motivation
            assert rt.counter("ltm_seeded.motivation") == recalled + more
            b._take_satisfactions(10_001)
        assert any(np.array_equal(g.vector(), stored[0].genome.vector()) for g in seeded)
        # A context of another behaviour on this island's key is rejected, not evolved on.
        wrong = msgspec.structs.replace(b.context, behavior="b_other", round=b.context.round + 1)
        run.runtimes["observer"].publisher(key).put(wrong)
        run.bus.run_until_idle()
        assert rt.status().rejected.get(key) == 1 and evolver.island.stm_version == b.context.round


def test_a_shipped_controller_that_loses_what_the_robot_obtained_is_withdrawn():
    """Probation: while a controller drives, the satisfactions obtained fall below half of
    what came before it; it is withdrawn, the gateway stops driving with it, the behaviour
    commands again and ships nothing for `probation` decisions, and the next controller
    must be imagined better than the withdrawn one."""
    from mdb import keys
    from mdb.lab.inprocess import replace_config
    from mdb.messages import Satisfaction

    def edit(name, conf):
        # Single exploring actions and unclamped imagination: on this seed the robot then
        # obtained something before the first controller shipped, so there is a bar to fall
        # below (asserted; with the paper deployment's clamp its first 16 decisions differ).
        conf = _evolved(name, conf)
        return replace_config(conf, controller__probation=3, explore_hold=1, clamp_to_support=False) \
            if name == "behavior" else conf

    with InProcessRun("deploy/evolved.toml", seed=3, edit=edit) as run:
        run.run(16)
        b = run.behavior
        assert b.shipped is not None and b.probation.baseline > 0 and run.link.executor.driven
        version = b.version
        say = run.runtimes["observer"].publisher(keys.satisfaction(run.deployment.robot))
        for seq in range(10_000, 10_003):     # the robot lost its ball
            say.put(Satisfaction(seq=seq, value=0.0, motivation="play"))
        run.bus.run_until_idle()
        b._take_satisfactions(10_003)
        assert b.shipped is None and b.withdrawn is not None and b.version == version + 1
        assert b.summary()["behaviors_withdrawn"] == 1 and b.shipped_message is None
        run.bus.run_until_idle()
        assert not run.link.executor.driven   # the gateway waits for commands again
        records = [run.step() for _ in range(3)]
        assert [r.source for r in records] == ["command"] * 3   # the cool-down: direct decisions
        assert b.cooldown == 0


def test_controllers_start_from_the_satisfaction_stm_when_the_targets_are_modelled_apart():
    """In the full experiment ball and dock are separate world models, none reading every
    input of a controller (ball and dock distance and angle, ...): the imagined start states
    come from the satisfaction model's STM, whose inputs are the controller's."""
    from mdb.lab.inprocess import replace_config

    def evolved(name, conf):
        # Controllers are evolved on every satisfaction input (the behaviour refuses evolved
        # selection with satisfaction_inputs_by_motivation): the memory and the behaviour
        # read every input here.
        if name in ("behavior", "memory"):
            conf = replace_config(conf, division__satisfaction_inputs_by_motivation={})
        return replace_config(conf, selection="evolved") if name == "behavior" else conf

    with InProcessRun("deploy/full.toml", seed=0, edit=evolved) as run:
        run.run(12)
        b = run.behavior
        assert all(not set(b.controller_inputs) <= set(s.inputs) for s in b.controllers.dynamics)
        starts = b.controllers.starts()
        slot = b.models.slots["s_satisfaction"]
        assert {"ball_distance", "ball_angle", "dock_distance", "dock_angle"} <= set(b.controller_inputs)
        assert len(slot.x) and starts.shape == (len(slot.x), len(b.controller_inputs))
        assert np.array_equal(starts, slot.x)


def test_a_frozen_controller_clamps_the_world_models_answers_as_the_behaviour_does():
    models = models_misled_by_the_distance()
    frozen = {m: s.current for m, s in models.slots.items()}
    d = DIVISION.normalize("ball_distance", 1.0)
    targets = {"w_ball_distance": np.array([[d - 0.02], [d - 0.005]], np.float32)}
    p = perception(-0.2, distance=1.0)

    def decide(targets) -> float:
        return frozen_controller(frozen, DIVISION, ACTIONS, {}, "angular_speed", 0, "play", targets=targets)(None, p)

    assert decide(None) > 0                              # the distance model's extrapolation decides
    assert decide(targets) == pytest.approx(-0.25)       # within its targets: centres the ball
    truth = frozen_controller(frozen, DIVISION, ACTIONS, {}, "angular_speed", 0, "play",
                              true_satisfaction=DmsConfig(), targets=targets)(None, p)
    assert truth == pytest.approx(-0.25)


def test_the_true_satisfaction_function_replaces_a_wrong_satisfaction_model():
    models = perfect_models()
    # A satisfaction model that likes the ball to the side: +|bearing|.
    wrong = Genome.from_vector([2, 2, 1], np.array([0, 0, 1, -1, 0, 0, 1, 1, 0.0]), activation="relu")
    frozen = {m: s.current for m, s in models.slots.items()} | {"s_satisfaction": wrong}
    p = perception(0.2)

    def decide(truth: DmsConfig | None) -> float:
        return frozen_controller(frozen, DIVISION, ACTIONS, {}, "angular_speed", 0, "play",
                                 true_satisfaction=truth)(None, p)

    assert decide(None) < 0                          # the learned model turns it away from a ball on its left
    assert decide(DmsConfig()) == pytest.approx(0.25)   # the truth turns it towards it
    # The truth's rating is the DMS's satisfaction of each predicted perception.
    im = TrueSatisfaction(DIVISION, models, "angular_speed", False, DmsConfig(), "play").imagine(p, ACTIONS, {})
    i = 3
    seen = perception(float(im.predicted["ball_angle"][i]), float(im.predicted["ball_distance"][i]))
    assert im.satisfaction[i] == pytest.approx(satisfaction("play", seen, DmsConfig()))
