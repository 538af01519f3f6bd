"""Group models (seed 000, III.3): a sensor group as one world model with an output per
sensor, through the division, the memory, the evolver on the bus, the behaviour and the lab."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mdb import keys
from mdb.config import resolve_path
from mdb.division import DivisionConfig, ModelOverride, divide
from mdb.genome import Genome
from mdb.messages import Action, ModelBest, Perception, decode, encode
from mdb.robot_config import load_robot
from services.behavior.imagination import Imagination
from services.behavior.models import CurrentModels
from services.memory.core import Memory, MemoryConfig
from services.memory.ltm import Ltm
from services.memory.stm import Stm, StmConfig
from tests.helpers.bus import PROGRESS_S, AliveWatch, publisher, spawn, stm_version_reached, terminate

ROBOT = load_robot(resolve_path("deploy/robots/aibo.toml"))
GROUPED = DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False, group_models=True)
K = 0.8 * 0.25 / np.pi   # as in test_behavior_logic: one iteration at w turns the bearing by 0.8 w


def test_the_division_makes_one_model_per_group_with_an_output_per_sensor():
    d = divide(ROBOT, GROUPED)
    assert sorted(d.models) == ["s_satisfaction", "w_ball"]
    w = d.models["w_ball"]
    assert w.outputs == ("ball_distance", "ball_angle") and w.n_outputs == 2
    assert w.inputs == ("ball_distance", "ball_angle", "angular_speed")
    assert d.models["s_satisfaction"].inputs == ("ball_distance", "ball_angle")
    with pytest.raises(ValueError, match="predicts 2 sensors, not one"):
        w.target
    # Two groups of one target are named after their sensors, not both after the target.
    split = divide(ROBOT, DivisionConfig(action_inputs=["angular_speed"], targets=["ball"], internal=False,
                                         group_models=True, groups=[["ball_distance"], ["ball_angle"]]))
    assert sorted(split.models) == ["s_satisfaction", "w_ball_angle", "w_ball_distance"]


def test_an_explicit_model_may_list_several_outputs_but_not_both_forms():
    d = divide(ROBOT, DivisionConfig(models=[
        ModelOverride(id="w_ball", kind="world", inputs=["ball_distance", "ball_angle", "angular_speed"],
                      outputs=["ball_distance", "ball_angle"]),
        ModelOverride(id="s", kind="satisfaction", inputs=["ball_distance", "ball_angle"], target="satisfaction")]))
    assert d.models["w_ball"].outputs == ("ball_distance", "ball_angle")
    assert d.models["w_ball"].needs_visible_t1 == ("ball",)
    with pytest.raises(ValueError, match="give either target or outputs"):
        ModelOverride(id="w", kind="world", inputs=["ball_angle"], target="ball_angle", outputs=["ball_angle"])
    with pytest.raises(ValueError, match="give either target or outputs"):
        ModelOverride(id="w", kind="world", inputs=["ball_angle"])
    with pytest.raises(ValueError, match="one output"):
        ModelOverride(id="s", kind="satisfaction", inputs=["ball_angle"], outputs=["satisfaction", "ball_angle"])


@pytest.mark.parametrize("strategy", ["fifo", "saliency", "coverage"])
def test_an_stm_holds_several_targets_per_sample_and_refuses_the_wrong_number(strategy):
    stm = Stm(StmConfig(capacity=4, strategy=strategy), 3, 2)
    rng = np.random.default_rng(0)
    for t in range(7):
        assert stm.add(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 2), t) or strategy == "saliency"
    assert stm.snapshot().targets.shape == (4, 2)
    with pytest.raises(ValueError, match="targets: 1 values, this STM holds 2"):
        stm.add(np.zeros(3), 0.5, 8)
    again = Stm(StmConfig(capacity=4, strategy=strategy), 3, 2)
    again.restore(stm.state())
    np.testing.assert_array_equal(again.snapshot().targets, stm.snapshot().targets)


def _perception(seq: int, d: float, a: float) -> Perception:
    return Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": False},
                      sensors={"ball_distance": d, "ball_angle": a, "dock_distance": 0.0, "dock_angle": 0.0,
                               "battery": 0.9, "head_angle": 0.0, "bump": 0.0})


def test_the_memory_gives_a_group_model_both_targets_and_names_them(tmp_path):
    m = Memory(MemoryConfig(division=GROUPED), ROBOT, Ltm(tmp_path / "m.sqlite"))
    m.add_perception(_perception(0, 1.0, 0.1))
    m.add_action(Action(seq=0, stamp=0.0, actuators={"angular_speed": 0.0, "linear_speed": 0.1}))
    assert "w_ball" in m.add_perception(_perception(1, 0.9, 0.2)).changed
    snap = m.snapshot("w_ball")
    assert snap.targets.cols == 2 and snap.target_names == ["ball_distance(t+1)", "ball_angle(t+1)"]
    d = m.division
    np.testing.assert_allclose(snap.targets.array()[0], [d.normalize("ball_distance", 0.9),
                                                         d.normalize("ball_angle", 0.2)], atol=1e-6)
    with pytest.raises(Exception, match=r"does not fit model w_ball \(3 inputs -> 2 outputs\)"):
        m.check_genome("w_ball", Genome.random([3, 4, 1], np.random.default_rng(0)), "ModelBest")


def test_imagination_takes_every_output_of_a_group_model():
    d = divide(ROBOT, GROUPED)
    models = CurrentModels.of(d)
    # [distance, angle](t+1) = [distance - 0.01, angle - K w]: a 3 -> 2 linear network.
    w = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, -K]])
    models.offer("w_ball", Genome.from_vector([3, 2], np.r_[w.reshape(-1), -0.01, 0.0], output_activation="linear"))
    models.offer("s_satisfaction", Genome.from_vector([2, 2, 1], np.array([0, 0, 1, -1, 0, 0, -1, -1, 0.0]),
                                                      activation="relu"))
    with pytest.raises(ValueError, match=r"does not fit model w_ball \(3 inputs -> 2 outputs\)"):
        models.offer("w_ball", Genome.random([3, 4, 1], np.random.default_rng(0)))
    actions = np.linspace(-0.25, 0.25, 11)
    im = Imagination(d, models, "angular_speed").imagine(_perception(1, 1.0, 0.2), actions, {})
    assert actions[im.best] == pytest.approx(0.25)                       # toward the ball
    assert im.predicted["ball_angle"][im.best] == pytest.approx(0.2 - 0.8 * 0.25, abs=1e-5)
    assert im.predicted["ball_distance"][im.best] < 1.0                   # the second output is used too


def test_the_lab_runs_the_paper_experiment_with_a_group_model_deterministically():
    from mdb.lab.inprocess import InProcessRun

    import msgspec

    def edit(name: str, conf):
        if name.startswith(("memory", "behavior")):   # the experiment's [division], as both read it
            conf = msgspec.structs.replace(conf, division=msgspec.structs.replace(conf.division, group_models=True))
        if name == "memory":   # the two world models' STMs: now w_ball's
            stms = dict(conf.stm_models)
            stms["w_ball"] = stms.pop("w_ball_angle")
            del stms["w_ball_distance"]
            return msgspec.structs.replace(conf, stm_models=stms)
        if name.startswith("behavior"):
            return conf
        if name in ("evolver-distance", "evolver-angle"):   # the two world models' islands: now w_ball's two
            return msgspec.structs.replace(conf, model="w_ball")
        return conf
    digests = []
    for _ in range(2):
        with InProcessRun("deploy/paper.toml", seed=3, edit=edit) as run:
            for _ in range(12):
                run.step()
            current = run.behavior.models.slots["w_ball"].current
            assert current is not None and current.layers[-1] == 2
            assert sorted(run.behavior.models.slots) == ["s_satisfaction", "w_ball"]
            digests.append(current.vector().tobytes())
    assert digests[0] == digests[1]


@pytest.mark.integration
def test_an_evolver_learns_a_group_model_from_a_real_memory(router, session, tmp_path):
    """ball_distance(t+1) = distance - 0.05, ball_angle(t+1) = 0.8 angle - 0.4 w: one island,
    networks 3 -> 8 -> 2, its best's MSE over both outputs falls."""
    (tmp_path / "memory.toml").write_text(
        f'[memory]\nltm_path = "{tmp_path / "m.sqlite"}"\n[memory.division]\naction_inputs = ["angular_speed"]\n'
        'targets = ["ball"]\ninternal = false\ngroup_models = true\n[memory.stm]\ncapacity = 60\n')
    (tmp_path / "evolver.toml").write_text(
        f'[evolver]\nmodel = "w_ball"\npace = "continuous"\ncheckpoint_dir = "{tmp_path}"\n'
        '[evolver.island.algorithm]\nname = "jade"\npopulation = 24\n')
    watch = AliveWatch(session, keys.alive("aibo"))
    memory = spawn(["run", "memory", "--config", str(tmp_path / "memory.toml")], router)
    procs = [memory]
    bests: list[ModelBest] = []
    cv = threading.Condition()

    def on_best(sample) -> None:
        with cv:
            bests.append(decode(ModelBest, sample.payload.to_bytes()))
            cv.notify_all()
    try:
        watch.wait_join("memory")
        p_pub, a_pub = publisher(session, keys.perception("aibo")), publisher(session, keys.action("aibo"))
        rng = np.random.default_rng(1)
        d, a = 3.5, 0.3
        with stm_version_reached(session, "w_ball", 60) as reached:
            for seq in range(61):
                w = float(rng.uniform(-0.25, 0.25))
                p_pub.put(encode(_perception(seq, d, a)))
                a_pub.put(encode(Action(seq=seq, stamp=seq * 0.8, actuators={"angular_speed": w, "linear_speed": 0.1})))
                d, a = d - 0.05, float(np.clip(0.8 * a - 0.4 * w, -0.6, 0.6))
            assert reached.wait(30)
        best_sub = session.declare_subscriber(keys.model_best("aibo", "w_ball", "*"), on_best)
        procs.append(spawn(["run", "evolver", "--config", str(tmp_path / "evolver.toml")], router))
        with cv:
            assert cv.wait_for(lambda: bests and bests[-1].fitness < 2e-4, PROGRESS_S)
        assert bests[-1].genome.layers == [3, 8, 2] and bests[-1].fitness < bests[0].fitness
        best_sub.undeclare()
    finally:
        for p in reversed(procs):
            terminate(p)
        watch.close()
