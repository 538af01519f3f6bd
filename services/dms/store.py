"""Q tables, and the drive model's runs, in SQLite, so that what the DMS learned survives
restarts."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np

from services.dms.drive_model import DriveModel, Run
from services.dms.qlearning import ObjectQLearning

SCHEMA = """
CREATE TABLE IF NOT EXISTS q (target TEXT, state INTEGER, action INTEGER, value REAL,
                              PRIMARY KEY (target, state, action));
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value REAL);
CREATE TABLE IF NOT EXISTS visits (target TEXT, state INTEGER, action INTEGER, n INTEGER,
                                   PRIMARY KEY (target, state, action));
CREATE TABLE IF NOT EXISTS drive_runs (n INTEGER PRIMARY KEY, skill TEXT, at TEXT, iterations INTEGER,
                                       seconds BLOB, sensors BLOB, caught BLOB, view TEXT, visible BLOB,
                                       catches BLOB);
"""
# Columns added to a table after it was first written, with the type each is added as: a
# store from before them gets them, NULL in its old rows.
ADDED_COLUMNS = {"drive_runs": {"view": "TEXT", "visible": "BLOB", "catches": "BLOB"}}


class QStore:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(str(self.path), isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.executescript(SCHEMA)
        for table, columns in ADDED_COLUMNS.items():
            have = {row[1] for row in self.db.execute(f"PRAGMA table_info({table})")}
            for name, kind in columns.items():
                if name not in have:
                    self.db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")

    def save(self, ql: ObjectQLearning) -> None:
        rows = [(t, s, a, float(table[s, a])) for t, table in ql.q.items()
                for s in range(table.shape[0]) for a in range(table.shape[1])]
        with self.db:
            self.db.execute("BEGIN")
            self.db.executemany("INSERT OR REPLACE INTO q VALUES (?,?,?,?)", rows)
            self.db.executemany("INSERT OR REPLACE INTO visits VALUES (?,?,?,?)",
                                [(t, s, a, int(n[s, a])) for t, n in ql.visits.items()
                                 for s in range(n.shape[0]) for a in range(n.shape[1])])
            self.db.executemany("INSERT OR REPLACE INTO meta VALUES (?,?)",
                                [("alpha", ql.alpha), ("temperature", ql.temperature), ("updates", ql.updates)])
            self.db.execute("COMMIT")

    def load(self, ql: ObjectQLearning) -> bool:
        """Fill ``ql`` from the database; False when nothing was stored yet."""
        rows = self.db.execute("SELECT target, state, action, value FROM q").fetchall()
        if not rows:
            return False
        stored = sorted({t for t, *_ in rows})
        if not set(stored) & set(ql.q):
            # Tables of another layout (per target against the one table over the skills,
            # [dms] q_tables) would be dropped in silence and the schedule restored beside
            # empty tables.
            raise ValueError(f"{self.path}: holds the Q tables {stored}, this configuration learns "
                             f"{sorted(ql.q)} ([dms] q_tables); move the file away or set q_tables back")
        for t, s, a, *_ in rows:
            table = ql.q.get(t)
            if table is not None and (s >= table.shape[0] or a >= table.shape[1]):
                # States of more drive levels ([dms] state_levels, rested_levels) or skills
                # that are gone would be dropped in silence.
                raise ValueError(f"{self.path}: holds Q table {t!r} state {s} action {a}, beyond this "
                                 f"configuration's {table.shape[0]} states x {table.shape[1]} actions "
                                 f"([dms] state_levels, rested_levels, skills); move the file away or set "
                                 "them back")
        for t, s, a, v in rows:   # every row fits: checked above
            table = ql.q.get(t)
            if table is not None:
                table[s, a] = v
        # A database written before visits were kept has none: every count starts at 0.
        for t, s, a, n in self.db.execute("SELECT target, state, action, n FROM visits").fetchall():
            table = ql.visits.get(t)
            if table is not None and s < table.shape[0] and a < table.shape[1]:
                table[s, a] = n
        meta = dict(self.db.execute("SELECT key, value FROM meta").fetchall())
        ql.alpha = meta.get("alpha", ql.alpha)
        ql.temperature = meta.get("temperature", ql.temperature)
        ql.updates = int(meta.get("updates", ql.updates))
        return True

    def save_runs(self, model: DriveModel) -> None:
        """Replace the stored runs with the drive model's kept runs (oldest first per skill)."""
        rows = [(skill, json.dumps(list(run.at)), len(run.seconds), run.seconds.astype("<f8").tobytes(),
                 run.sensors.astype("<f8").tobytes(), _bits(run.caught),
                 json.dumps(list(run.view)), _bits(run.visible), _bits(run.catches))
                for skill, runs in model.runs.items() for run in runs]
        with self.db:
            self.db.execute("BEGIN")
            self.db.execute("DELETE FROM drive_runs")
            self.db.executemany("INSERT INTO drive_runs (skill, at, iterations, seconds, sensors, caught, view, "
                                "visible, catches) VALUES (?,?,?,?,?,?,?,?,?)", rows)
            self.db.execute("COMMIT")

    def load_runs(self, model: DriveModel) -> int:
        """Give the drive model the stored runs; how many there were."""
        runs = []
        widths = (len(model.deficits), len(model.targets))
        for n, skill, at, k, seconds, sensors, caught, view, visible, catches in self.db.execute(
                "SELECT n, skill, at, iterations, seconds, sensors, caught, view, visible, catches FROM drive_runs "
                "ORDER BY n"):
            if skill not in model.runs:
                raise ValueError(f"{self.path}: holds drive model runs of skill {skill!r}, which this "
                                 f"configuration does not have ({sorted(model.runs)}); move the file away")
            run = Run(np.frombuffer(seconds, "<f8").copy(), np.frombuffer(sensors, "<f8").copy(),
                      _unbits(caught), tuple(json.loads(at)),
                      # a run stored before the view was kept has none (NULL)
                      tuple(json.loads(view)) if view is not None else (),
                      _unbits(visible),
                      # a run stored before catches were kept apart from "at the target" has none
                      _unbits(catches))
            if (run.sensors.size != k * widths[0] or run.caught.size != k * widths[1]
                    or len(run.at) not in (0, widths[1]) or len(run.view) not in (0, widths[1])
                    or any(a is not None and a.size != k * widths[1] for a in (run.visible, run.catches))):
                raise ValueError(f"{self.path}: drive model run {n} ({skill}) is not of {widths[0]} deficit "
                                 f"drives and {widths[1]} targets, as this configuration's drives and skills "
                                 "are; move the file away")
            run.sensors, run.caught = run.sensors.reshape(k, widths[0]), run.caught.reshape(k, widths[1])
            run.visible, run.catches = (None if a is None else a.reshape(k, widths[1])
                                        for a in (run.visible, run.catches))
            runs.append((skill, run))
        model.restore(runs)
        return len(runs)

    def close(self) -> None:
        self.db.close()


def _bits(a: np.ndarray | None) -> bytes | None:
    """A bool array as one byte per element (None: NULL)."""
    return None if a is None else a.astype(np.uint8).tobytes()


def _unbits(blob: bytes | None) -> np.ndarray | None:
    return None if blob is None else np.frombuffer(blob, np.uint8).astype(bool)
