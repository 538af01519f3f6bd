"""What a process knows of the run it belongs to: id, directory, recording, seed, timing.

The launcher (``mdb up``) hands these to every process it starts as environment variables;
``mdb run`` and ``mdb sim`` take them as flags too (a worker started by hand joins a run
with ``--run-id`` and ``--rerun``); the in-process lab builds them directly. Services read
them from their runtime (``rt.run``), never from the environment.

- ``seed``: the run seed. Every component derives its own generator from it and its name
  (:meth:`RunContext.seed_for`), so one number reproduces a whole run.
- ``timing``: ``free`` (a live robot iterates at its own pace; the deliberative side keeps
  up as it can) or ``lockstep`` (each iteration waits until every model has evolved on the
  newest STM and the behaviour has commanded: runs are reproducible).
"""

from __future__ import annotations

import argparse
import os
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping

import numpy as np

TIMINGS = ("free", "lockstep")


def derive_seed(seed: int, *parts: object) -> int:
    """A 63-bit seed for one component: the run seed and the component's name, hashed."""
    entropy = [int(seed) & 0xFFFF_FFFF_FFFF_FFFF] + [zlib.crc32(str(p).encode()) for p in parts]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> np.uint64(1))


@dataclass(frozen=True)
class RunContext:
    run_id: str = ""
    run_dir: Path | None = None
    rerun: str = "off"           # off | file:DIR | grpc:URL
    seed: int = 0
    timing: str = "free"

    def __post_init__(self) -> None:
        if self.timing not in TIMINGS:
            raise ValueError(f"timing: expected one of {', '.join(TIMINGS)}, got {self.timing!r}")
        if self.rerun not in ("", "off") and not self.rerun.startswith(("file:", "grpc:")):
            raise ValueError(f"rerun: expected off, file:DIR or grpc:URL, got {self.rerun!r}")

    @property
    def lockstep(self) -> bool:
        return self.timing == "lockstep"

    def seed_for(self, *parts: object) -> int:
        return derive_seed(self.seed, *parts)

    def path(self, name: str, fallback: str) -> Path:
        """``name`` in the run directory, or ``fallback`` in the working directory without one."""
        return self.run_dir / name if self.run_dir is not None else Path(fallback)

    @classmethod
    def from_env(cls, env: Mapping[str, str] = os.environ) -> "RunContext":
        try:
            seed = int(env.get("MDB_SEED") or 0)
        except ValueError:
            raise ValueError(f"MDB_SEED: expected an integer, got {env['MDB_SEED']!r}") from None
        return cls(run_id=env.get("MDB_RUN_ID", ""),
                   run_dir=Path(env["MDB_RUN_DIR"]) if env.get("MDB_RUN_DIR") else None,
                   rerun=env.get("MDB_RERUN", "off") or "off", seed=seed,
                   timing=env.get("MDB_TIMING", "free") or "free")

    def to_env(self) -> dict[str, str]:
        env = {"MDB_SEED": str(self.seed), "MDB_TIMING": self.timing, "MDB_RERUN": self.rerun or "off"}
        if self.run_id:
            env["MDB_RUN_ID"] = self.run_id
        if self.run_dir is not None:
            env["MDB_RUN_DIR"] = str(self.run_dir)
        return env

    def with_args(self, ns: argparse.Namespace) -> "RunContext":
        """Flags over the environment (``--run-id``, ``--rerun``, ``--seed``, ``--timing``)."""
        changes = {}
        if getattr(ns, "run_id", None):
            changes["run_id"] = ns.run_id
        if getattr(ns, "rerun", None):
            changes["rerun"] = ns.rerun
        if getattr(ns, "seed", None) is not None:
            changes["seed"] = ns.seed
        if getattr(ns, "timing", None):
            changes["timing"] = ns.timing
        return replace(self, **changes)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("run")
    g.add_argument("--run-id", help="join this run: its recording id (env MDB_RUN_ID; `mdb up` sets it)")
    g.add_argument("--rerun", metavar="SINK",
                   help="where traces go: off | file:DIR | grpc:URL (env MDB_RERUN; default off)")
    g.add_argument("--seed", type=int, help="run seed every generator derives from (env MDB_SEED; default 0)")
    g.add_argument("--timing", choices=TIMINGS, help="free or lockstep (env MDB_TIMING; default free)")
