"""The whole MDB through the real launcher: router, gateway, simulated robot, memory, one
evolver island per model, DMS (fixed motivation) and behaviour. The robot learns from
scratch to catch the ball: it ends up catching far more often than a random controller,
near the rate of an oracle that steers with the ground-truth bearing."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.helpers.baselines import catches, iterations_per_catch
from tests.helpers.bus import REPO, child_env
from tests.helpers.deploy import paper_deployment

pytestmark = pytest.mark.system

ITERATIONS = 240


def test_the_robot_learns_to_catch_the_ball(tmp_path):
    path, _ = paper_deployment(tmp_path, ITERATIONS, rerun="file")
    out = subprocess.run([sys.executable, "-m", "mdb", "up", str(path)], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    (run,) = list((tmp_path / "runs").iterdir())
    summary = json.loads((run / "robot-summary.json").read_text())
    assert summary["iterations"] == ITERATIONS
    learner = [e["iteration"] for e in summary["events"] if e["event"] == "catch"]
    oracle, random = catches("oracle", 0, ITERATIONS), catches("random", 0, ITERATIONS)
    half = ITERATIONS // 2
    ipc = {"learner, second half": iterations_per_catch(learner, half, ITERATIONS),
           "learner, first 60": iterations_per_catch(learner, 0, 60),
           "oracle": iterations_per_catch(oracle, 0, ITERATIONS),
           "random": iterations_per_catch(random, 0, ITERATIONS)}
    print(ipc)
    assert summary["action_sources"].get("command", 0) >= 0.95 * ITERATIONS  # decided by the MDB, on time
    assert ipc["random"] > 3 * ipc["oracle"]                   # the task is not trivial
    assert ipc["learner, second half"] < 2.0 * ipc["oracle"]   # learned: near the oracle
    assert ipc["learner, second half"] < ipc["random"] / 2     # and far from chance
    # One recording, every service in it under its own prefix (read back from the .rrd files).
    from rerun.chunk import RrdReader

    entities, recordings = set(), set()
    for rrd in (run / "rrd").glob("*.rrd"):
        reader = RrdReader(rrd)
        entities |= {c.entity_path.split("/")[1] for c in reader.stream().to_chunks()}
        recordings |= {r.recording_id for r in reader.recordings()}
    assert {"gateway", "sim", "memory", "evolver", "dms", "behavior"} <= entities
    assert len(recordings) == 1
