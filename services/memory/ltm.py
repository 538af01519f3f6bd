"""Long-term memory in SQLite: models that proved successful and stable, with their context.

One database file per memory service (WAL journal, ``synchronous=FULL``: an entry whose
``store`` returned is on disk and survives a SIGKILL or a power cut). Retrieval re-scores
every stored model of a model id on the current STM and returns the best ``k``, those of
the asked motivation first. Each model id keeps at most ``max_per_model`` entries; when
full, the oldest entry of the motivation with the most entries makes room. Not the worst
stored fitness: fitnesses were measured on different STMs, and the lowest belong to young
models fitted to a few alike samples, which would then never leave. A model is stored
again only once it is clearly better on the current data (``criterion``), so under one
motivation a newer entry supersedes the older ones.

The STM state is kept in the same database (table ``stm``) so that a restarted memory
service resumes with the samples it had.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdb.genome import Genome, mse

SCHEMA = """
CREATE TABLE IF NOT EXISTS ltm (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    model TEXT NOT NULL,
    motivation TEXT NOT NULL,
    layers TEXT NOT NULL,
    activation TEXT NOT NULL,
    output_activation TEXT NOT NULL,
    weights BLOB NOT NULL,
    fitness REAL NOT NULL,
    fitness_history TEXT NOT NULL,
    stm_summary TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS ltm_model ON ltm (model, fitness);
CREATE TABLE IF NOT EXISTS stm (
    model TEXT PRIMARY KEY,
    state BLOB NOT NULL,
    saved REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS stm_versions (
    model TEXT PRIMARY KEY,
    reserved INTEGER NOT NULL
);
"""


@dataclass
class Entry:
    model: str
    genome: Genome
    fitness: float
    motivation: str = ""
    fitness_history: tuple[float, ...] = ()
    stm_summary: dict | None = None
    created: float = 0.0
    entry_id: int = 0
    score: float | None = None     # MSE on the STM it was retrieved for


class Ltm:
    def __init__(self, path: str | Path, max_per_model: int = 20) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self.max_per_model = max_per_model
        self.db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.executescript(SCHEMA)

    def close(self) -> None:
        self.db.close()

    def store(self, entry: Entry) -> int:
        """Store ``entry`` (making room when the model is full); its id."""
        g = entry.genome
        with self.db:  # one transaction: the bound and the insert together
            self.db.execute("BEGIN IMMEDIATE")
            rows = self.db.execute("SELECT id, motivation FROM ltm WHERE model = ? ORDER BY created, id",
                                   (entry.model,)).fetchall()
            if len(rows) >= self.max_per_model:
                counts = Counter(m for _, m in rows)
                # The most crowded motivation gives up its oldest; on a tie, the newcomer's own.
                crowded = max(counts, key=lambda m: (counts[m], m == entry.motivation))
                oldest = next(i for i, m in rows if m == crowded)
                self.db.execute("DELETE FROM ltm WHERE id = ?", (oldest,))
            cur = self.db.execute(
                "INSERT INTO ltm (model, motivation, layers, activation, output_activation, weights,"
                " fitness, fitness_history, stm_summary, created) VALUES (?,?,?,?,?,?,?,?,?,?)",
                (entry.model, entry.motivation, json.dumps(g.layers), g.activation, g.output_activation,
                 g.weights, entry.fitness, json.dumps(list(entry.fitness_history)),
                 json.dumps(entry.stm_summary or {}), entry.created or time.time()))
            self.db.execute("COMMIT")
            return int(cur.lastrowid)

    def entries(self, model: str) -> list[Entry]:
        """``model``'s entries, newest first."""
        rows = self.db.execute(
            "SELECT id, model, motivation, layers, activation, output_activation, weights, fitness,"
            " fitness_history, stm_summary, created FROM ltm WHERE model = ? ORDER BY created DESC, id DESC",
            (model,)).fetchall()
        out = []
        for r in rows:
            genome = Genome(layers=json.loads(r[3]), activation=r[4], output_activation=r[5], weights=r[6])
            out.append(Entry(model=r[1], genome=genome, fitness=r[7], motivation=r[2],
                             fitness_history=tuple(json.loads(r[8])), stm_summary=json.loads(r[9]),
                             created=r[10], entry_id=r[0]))
        return out

    def best(self, model: str, k: int, inputs: np.ndarray, targets: np.ndarray,
             motivation: str = "") -> list[Entry]:
        """The ``k`` entries of ``model`` to seed it with: those stored under ``motivation``
        first (when given), each group by its MSE on the given STM.

        The context comes first because seeding happens as the motivation changes, while
        the STM still holds the old motivation's samples: ranked by that error alone, the
        models of the motivation being left won (measured: returning to play brought back
        three energy models and ranked the play one last)."""
        scored = []
        for e in self.entries(model):
            if e.genome.n_inputs != inputs.shape[1] or e.genome.n_outputs != targets.shape[1]:
                continue  # an older division with other inputs: it cannot serve this STM
            e.score = mse(e.genome, inputs, targets)
            scored.append(e)
        scored.sort(key=lambda e: e.score)
        return self.by_context(scored, motivation)[:k]

    @staticmethod
    def by_context(entries: list[Entry], motivation: str) -> list[Entry]:
        """``entries`` with those stored under ``motivation`` first, the order kept within."""
        if not motivation:
            return entries
        return sorted(entries, key=lambda e: e.motivation != motivation)

    def count(self, model: str | None = None) -> int:
        if model is None:
            return self.db.execute("SELECT COUNT(*) FROM ltm").fetchone()[0]
        return self.db.execute("SELECT COUNT(*) FROM ltm WHERE model = ?", (model,)).fetchone()[0]

    # --- the STM journal ---------------------------------------------------------------

    def save_stm(self, states: dict[str, bytes]) -> None:
        with self.db:
            self.db.execute("BEGIN")
            now = time.time()
            self.db.executemany("INSERT OR REPLACE INTO stm (model, state, saved) VALUES (?,?,?)",
                                [(m, s, now) for m, s in states.items()])
            self.db.execute("COMMIT")

    def reserve_versions(self, model: str, upto: int) -> None:
        """Record that STM versions of ``model`` below ``upto`` may have been announced."""
        with self.db:
            self.db.execute("INSERT OR REPLACE INTO stm_versions (model, reserved) VALUES (?, ?)", (model, upto))

    def reserved_versions(self) -> dict[str, int]:
        return {m: int(v) for m, v in self.db.execute("SELECT model, reserved FROM stm_versions")}

    def load_stm(self) -> dict[str, bytes]:
        return {m: s for m, s in self.db.execute("SELECT model, state FROM stm")}
