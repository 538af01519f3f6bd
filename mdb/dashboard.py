"""The run's Rerun dashboard: a default blueprint, and ``mdb view`` to merge and open a run.

Every process writes ``<run>/rrd/<process>.rrd`` under one recording id; ``mdb view RUN``
merges them (with the blueprint) into ``<run>/all.rrd`` and opens the viewer on it.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import rerun.blueprint as rrb

from mdb.trace import APP_ID

log = logging.getLogger("mdb.dashboard")


def blueprint(robot: str = "aibo") -> rrb.Blueprint:
    """Camera and blobs, the top-down world, perception and actions, the models against
    their STMs (the paper's Fig. 3), best fitness per island, drives, wellbeing, Q values."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(name="camera and blobs", origin=f"gateway/{robot}/camera"),
                rrb.Spatial2DView(name="world (top-down)", origin=f"sim/{robot}/world"),
                rrb.Spatial2DView(name="STM vs model (Fig. 3)", origin="behavior/stm_vs_model"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="perception", origin=f"gateway/{robot}/perception"),
                rrb.TimeSeriesView(name="action", origin=f"gateway/{robot}/action"),
                rrb.TimeSeriesView(name="best fitness per island", origin="evolver"),
                rrb.TimeSeriesView(name="STM and LTM", origin="memory"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="drives and wellbeing", contents=["dms/drives/**", "dms/wellbeing",
                                                                          "dms/satisfaction"]),
                rrb.TimeSeriesView(name="Q values and planned values", contents=["dms/q/**", "dms/planned/**"]),
                rrb.TextLogView(name="motivation and decisions",
                               contents=["dms/motivation", "dms/skill_endings", "behavior/decision"]),
            ),
        ),
        collapse_panels=True,
    )


def save_blueprint(run_dir: Path, robot: str = "aibo") -> Path:
    path = run_dir / "blueprint.rbl"
    blueprint(robot).save(APP_ID, path)
    return path


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if not found:
        raise FileNotFoundError("the rerun viewer (from rerun-sdk) is not installed in this environment")
    return found


def merge(run_dir: Path, robot: str = "aibo", compact: bool = True) -> Path:
    """All of a run's recordings and the blueprint in one file, ``<run>/all.rrd``; with
    ``compact``, small chunks are compacted into few (``rerun rrd optimize``): smaller, and
    faster to open."""
    run_dir = Path(run_dir)
    parts = sorted((run_dir / "rrd").glob("*.rrd"))
    if not parts:
        raise FileNotFoundError(f"{run_dir}: no recordings in {run_dir / 'rrd'} (was the run started with --rerun off?)")
    out = run_dir / "all.rrd"
    env = {**os.environ, "RUST_LOG": "warn"}
    with open(out, "wb") as f:
        command = ["optimize", "--max-size", "4MiB"] if compact else ["merge"]
        done = subprocess.run([rerun_cli(), "rrd", *command, *map(str, parts), str(save_blueprint(run_dir, robot))],
                              stdout=f, stderr=subprocess.PIPE, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"rerun rrd {command[0]} failed: {done.stderr.strip()[-500:]}")
    return out


def view(run_dir: str, open_viewer: bool = True, web: bool = False, compact: bool = True) -> int:
    path = merge(Path(run_dir), compact=compact)
    print(f"merged {path}")
    if open_viewer:
        args = [rerun_cli(), str(path)] + (["--web-viewer"] if web else [])
        return subprocess.call(args)
    return 0
