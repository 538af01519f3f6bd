"""Migration in a lockstep run: migrants exchanged at version boundaries, never mid-version.

Free-running islands apply a sibling's migrants whenever they arrive, between two slices of
generations; how many generations an island has run by then depends on the machine's load,
so two runs of the same seed part ways at the first exchange. (Measured: the evolved
deployment's two controller islands made a lockstep run over the bus act differently from
the same run in one process on a loaded 2-core machine.)

In lockstep each island instead sends one :class:`~mdb.messages.Migrants` per version it
finishes, tagged with that version (with no genomes when ``migrate_every`` generations have
not passed since its last migrants: the message then only says "done"). Before an island
starts evolving on a new version it waits until every live sibling has said "done" for the
version the island itself finished last, and takes in exactly those siblings' migrants of
versions up to that one, in (version, worker) order. What a population holds at the start
of each version is then a function of the seeds alone.

No deadlock: of two islands waiting on each other, the one that finished the older version
is never waiting (its sibling is done with a version at least as new), and each version an
island finishes is at least as new as any its siblings finished before it started.
"""

from __future__ import annotations

from mdb.messages import Migrants

HELD = 1024   # migrants held at most (a sender far ahead, or one that is no sibling)


class LockstepExchange:
    """The migrants held for an island until its next version starts (no bus here)."""

    def __init__(self, migrate_every: int) -> None:
        self.migrate_every = migrate_every
        self.inbox: list[Migrants] = []
        self.done: dict[str, int] = {}        # sibling -> newest version it sent migrants for
        self.finished = -1                    # the newest version this island finished
        self.sent_at = 0                      # this island's generation at its last migrants

    # --- sending ------------------------------------------------------------------------

    def due(self, generation: int) -> bool:
        """Whether the migrants of the version just finished carry genomes."""
        return generation - self.sent_at >= self.migrate_every

    def sent(self, version: int, generation: int, with_genomes: bool) -> None:
        self.finished = max(self.finished, version)
        if with_genomes:
            self.sent_at = generation

    # --- receiving ----------------------------------------------------------------------

    def receive(self, m: Migrants) -> None:
        self.done[m.worker] = max(m.stm_version, self.done.get(m.worker, -1))
        self.inbox.append(m)
        del self.inbox[:-HELD]

    def sibling_left(self, worker: str) -> None:
        """A sibling gone is not waited for; what it sent before it left still counts."""
        self.done.pop(worker, None)

    def waiting_for(self, siblings: set[str]) -> list[str]:
        """The live siblings not yet done with the version this island finished last."""
        if self.finished < 0:
            return []            # a first version: nothing was exchanged before it
        return [w for w in sorted(siblings) if self.done.get(w, -1) < self.finished]

    def take(self) -> list[Migrants]:
        """The migrants of versions up to the one this island finished last, in order."""
        ready = sorted((m for m in self.inbox if m.stm_version <= self.finished),
                       key=lambda m: (m.stm_version, m.worker, m.generation))
        self.inbox = [m for m in self.inbox if m.stm_version > self.finished]
        return ready
