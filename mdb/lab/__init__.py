"""The lab: the MDB's services composed in one process for reproducible experiments, and
the measures of what they learned. Benchmarks and tests use it; services never do."""

from mdb.lab.inprocess import InProcessRun, Iteration, replace_config, world_and_robot

__all__ = ["InProcessRun", "Iteration", "replace_config", "world_and_robot"]
