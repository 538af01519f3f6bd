"""The whole MDB through the real launcher, in lockstep: router, gateway, simulated robot,
memory, one evolver island per model, DMS (fixed motivation) and behaviour. A lockstep run
depends on its seed alone on one machine (another CPU rounds differently and takes another
path), so what it learned is asserted with bounds that hold on any path; the same
deployment in one process (mdb.lab) makes the very same decisions."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from mdb.lab import InProcessRun
from tests.helpers.baselines import catches, iterations_per_catch
from tests.helpers.bus import REPO, child_env
from tests.helpers.deploy import paper_deployment

pytestmark = pytest.mark.system

ITERATIONS = 240
SEED = 0


def lockstep_run(tmp_path: Path, iterations: int, seed: int, rerun: str = "off",
                 edits: dict[str, str] | None = None, deployment: str = "deploy/paper.toml",
                 processes: str = "") -> dict[str, dict]:
    """``mdb up --lockstep --seed`` of a paper deployment; the run's summary files by name."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    path, _ = paper_deployment(tmp_path, iterations, rerun=rerun, experiment_edits=edits, deployment=deployment,
                               processes=processes)
    out = subprocess.run([sys.executable, "-m", "mdb", "up", str(path), "--lockstep", "--seed", str(seed)],
                         cwd=REPO, env=child_env(), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    (run,) = list((tmp_path / "runs").iterdir())
    files = {f.name.removesuffix(".json"): json.loads(f.read_text()) for f in run.glob("*summary.json")}
    files["dir"] = run
    return files


def test_two_lockstep_runs_over_the_bus_and_one_in_process_make_identical_decisions(tmp_path):
    a = lockstep_run(tmp_path / "a", 60, SEED)
    b = lockstep_run(tmp_path / "b", 60, SEED)
    with InProcessRun(tmp_path / "a" / "deploy.toml", seed=SEED) as lab:
        lab.run(60)
        lab_actions, lab_decisions, lab_models = lab.actions.summary(), lab.behavior.digest.summary(), \
            lab.behavior.summary()["models"]
    for run in (a, b):
        assert run["robot-summary"]["action_sources"] == {"command": 60}
    # Bit-identical action sequences and behaviour decisions (imagined satisfaction, chosen
    # action, each model's fitness): across runs over the bus and across the two transports.
    assert a["robot-summary"]["actions"]["sha256"] == b["robot-summary"]["actions"]["sha256"] == lab_actions["sha256"]
    assert a["behavior-summary"]["digest"]["sha256"] == b["behavior-summary"]["digest"]["sha256"] \
        == lab_decisions["sha256"]
    assert a["behavior-summary"]["models"] == b["behavior-summary"]["models"] == json.loads(json.dumps(lab_models))
    assert lab_decisions["count"] == 60


def test_two_islands_of_a_world_model_over_the_bus_act_as_in_one_process(tmp_path):
    """A second island of the bearing model, a process of its own: the two exchange
    migrants between STM versions only, so what each population holds when a version
    starts depends on the seed alone, and the run over the bus makes the same decisions
    as the same deployment in one process (where both islands are seen to take migrants in)."""
    n = 30
    second = ('[[process]]\nname = "evolver-angle-2"\ncommand = ["run", "evolver", "--config", '
              '"deploy/experiments/paper.toml", "--model", "w_ball_angle"]\n')
    run = lockstep_run(tmp_path, n, SEED, processes=second)
    behavior = run["behavior-summary"]
    islands = behavior["islands"]["w_ball_angle"]
    assert set(islands) == {"evolver-angle", "evolver-angle-2"}
    assert islands["evolver-angle"]["bests"] == islands["evolver-angle-2"]["bests"] > 0   # one per STM version each
    with InProcessRun(tmp_path / "deploy.toml", seed=SEED) as lab:
        lab.run(n)
        for name in ("evolver-angle", "evolver-angle-2"):
            assert lab.runtimes[name].counter("migrants_in") > 0
        assert lab.actions.summary()["sha256"] == run["robot-summary"]["actions"]["sha256"]
        assert lab.behavior.digest.summary()["sha256"] == behavior["digest"]["sha256"]


def test_the_robot_learns_to_catch_the_ball(tmp_path):
    run = lockstep_run(tmp_path, ITERATIONS, SEED, rerun="file")
    robot = run["robot-summary"]
    assert robot["iterations"] == ITERATIONS and robot["timing"] == "lockstep"
    assert robot["action_sources"] == {"command": ITERATIONS}   # every iteration decided by the MDB
    learner = robot["catch_iterations"]
    assert robot["oracle_catches"] == catches("oracle", SEED, ITERATIONS)   # same seeded world
    oracle, random = catches("oracle", SEED, ITERATIONS), catches("random", SEED, ITERATIONS)
    third = ITERATIONS // 3
    # Before it has learned: the behaviour's exploration phase (epsilon from 1 down), which
    # is also about how long the models take to drive the robot (bench/learning.py).
    exploring = tomllib.loads((REPO / "deploy/experiments/paper.toml").read_text())["behavior"]["explore_iterations"]
    ipc = {"learner, exploring": iterations_per_catch(learner, 0, exploring),
           "learner, first third": iterations_per_catch(learner, 0, third),
           "learner, last third": iterations_per_catch(learner, 2 * third, ITERATIONS),
           "oracle": iterations_per_catch(oracle, 0, ITERATIONS),
           "random": iterations_per_catch(random, 0, ITERATIONS)}
    print(ipc)
    # A lockstep run depends on its seed alone on one machine, but not across machines: the
    # BLAS and the compiled kernels round differently on another CPU, and the run takes
    # another path. Seed 0's last third was 10.0 iterations per catch (1.2x the oracle, 30
    # while exploring) on one machine and 13.3 (1.6x, 15 while exploring) on another, from
    # the same code. So the bounds are what learning gives on any path, with room for one
    # catch more or less: an untrained robot is random-like (bench/learning.py: competence
    # about -0.4 in the first 5 iterations), so far beyond chance means it learned. (Its
    # exploring phase, 30 iterations with 1-3 catches by luck, is no stable yardstick.)
    assert ipc["random"] > 2 * ipc["oracle"]                      # the task is not trivial
    assert ipc["learner, last third"] < ipc["random"] / 2            # far beyond chance...
    assert ipc["learner, last third"] < 2 * ipc["oracle"]            # ...and near the oracle
    learned = run["summary"]["learned"]
    assert learned["iterations_per_catch"]["learner"]["last_third"] == pytest.approx(ipc["learner, last third"], abs=0.01)
    assert learned["iterations_per_catch"]["oracle"]["first_third"] == pytest.approx(
        iterations_per_catch(oracle, 0, third), abs=0.01)
    assert learned["dms"]["skills_per_motivation"] == {"play": {"chase_ball": ITERATIONS}}
    # One recording, every service in it under its own prefix (read back from the .rrd files).
    from rerun.chunk import RrdReader

    entities, recordings = set(), set()
    for rrd in (run["dir"] / "rrd").glob("*.rrd"):
        reader = RrdReader(rrd)
        entities |= {c.entity_path.split("/")[1] for c in reader.stream().to_chunks()}
        recordings |= {r.recording_id for r in reader.recordings()}
    assert {"gateway", "sim", "memory", "evolver", "dms", "behavior"} <= entities
    assert len(recordings) == 1


def test_evolved_controllers_drive_the_robot_through_the_gateway(tmp_path):
    """selection = "evolved" over the real bus and processes: the behaviour commands while
    it explores, then ships controllers; the gateway's reactive executor drives the robot
    with them, on the brain's go-ahead in lockstep (without it the robot ran ahead of its
    brain: 36 iterations acted against 15 decisions). The go-ahead names its controller's
    version: before it did, a go-ahead that overtook its controller (another key, another
    callback thread) let the previous one act, and two runs diverged at iteration 7. Now
    the run over the bus and the same deployment in one process act alike."""
    n = 40
    run = lockstep_run(tmp_path, n, SEED, deployment="deploy/evolved.toml", edits={
        # evolved by the behaviour's command line; no probation: every controller drives on
        'selection = "direct"': 'selection = "direct"\nevolve_every = 2\ncontroller = { probation = 0 }',
        "explore_iterations = 30": "explore_iterations = 4"})
    sources = run["robot-summary"]["action_sources"]
    behavior = run["behavior-summary"]
    assert sum(sources.values()) == n
    assert sources["command"] >= 4                       # the exploring decisions
    assert sources["behavior"] >= n // 2                 # then the shipped controllers
    assert behavior["decisions"]["controller"] == sources["behavior"]
    assert behavior["behaviors_shipped"] >= 1
    # The controllers came from the two controller islands, processes of their own on the bus.
    islands = behavior["islands"]["b_angular_speed"]
    assert set(islands) == {"evolver-behavior", "evolver-behavior-2"}
    assert sum(seen["adopted"] for seen in islands.values()) == behavior["behaviors_shipped"]
    assert behavior["contexts"] >= n // 2 // 2
    with InProcessRun(tmp_path / "deploy.toml", seed=SEED) as lab:
        lab.run(n)
        assert lab.actions.summary()["sha256"] == run["robot-summary"]["actions"]["sha256"]
        assert lab.behavior.digest.summary()["sha256"] == behavior["digest"]["sha256"]
