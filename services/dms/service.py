"""The DMS process: perceptions and actions in; satisfaction for every iteration and the
motivation state out; Q tables in SQLite; traces to Rerun."""

from __future__ import annotations

import os
from pathlib import Path

import rerun as rr

from mdb import keys
from mdb.messages import Action, Motivation, Perception, Satisfaction
from mdb.runtime import Runtime
from mdb.service import ServiceSpec
from mdb.trace import Tracer, open_recording
from services.dms.core import Dms, DmsConfig, satisfaction
from services.dms.store import QStore

NAME = "dms"


class DmsService:
    def __init__(self, rt: Runtime, conf: DmsConfig) -> None:
        self.rt, self.conf = rt, conf
        self.dms = Dms(conf)
        run_dir = os.environ.get("MDB_RUN_DIR")
        path = conf.db_path or (str(Path(run_dir) / "dms.sqlite") if run_dir else f"dms-{rt.robot}.sqlite")
        self.store = QStore(path)
        if self.store.load(self.dms.q):
            rt.log.info("Q tables restored from %s (%d updates)", path, self.dms.q.updates)
        self.actions: dict[int, Action] = {}
        self.tracer = Tracer(open_recording(f"{NAME}-{rt.instance}"))
        r = rt.robot
        self.sat_pub = rt.publisher(keys.satisfaction(r))
        self.mot_pub = rt.publisher(keys.motivation(r))
        rt.subscribe(keys.action(r), Action, self._on_action)
        rt.subscribe(keys.perception(r), Perception, self._on_perception)

    def _on_action(self, a: Action, key: str) -> None:
        self.actions[a.seq] = a
        for old in [s for s in self.actions if s < a.seq - 50]:
            del self.actions[old]

    def _on_perception(self, p: Perception, key: str) -> None:
        for needed in ("battery",):
            if needed not in p.sensors:
                self.rt.reject(key, f"Perception: missing sensor {needed!r} the drives need")
                return
        updates = self.dms.q.updates
        skill, changed = self.dms.step(p)
        if self.dms.q.updates != updates:
            self.store.save(self.dms.q)
        if changed:
            self.rt.log.info("iteration %d: skill %s (motivation %s), drives %s", p.seq, skill.name,
                             skill.motivation, {k: round(v, 2) for k, v in self.dms.drives.items()})
            self.rt.count("motivation_changes")
        value = satisfaction(skill.motivation, p, self.actions.get(p.seq - 1), self.conf)
        self.sat_pub.put(Satisfaction(seq=p.seq, value=value, motivation=skill.motivation))
        q_values = self.dms.q_values(p)
        wellbeing = self.dms.wellbeing()
        self.mot_pub.put(Motivation(stamp=p.stamp, seq=p.seq, motivation=skill.motivation, skill=skill.name,
                                    skill_state=self.dms.states[skill.name], drives=dict(self.dms.drives),
                                    wellbeing=wellbeing, q_values=q_values))
        self.rt.set_status(skill=skill.name, motivation=skill.motivation, wellbeing=wellbeing,
                           drives=dict(self.dms.drives), q_updates=self.dms.q.updates)
        drives = dict(self.dms.drives)

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("iteration", sequence=p.seq)
            for name, v in drives.items():
                rec.log(f"dms/drives/{name}", rr.Scalars(v))
            rec.log("dms/wellbeing", rr.Scalars(wellbeing))
            rec.log("dms/satisfaction", rr.Scalars(value))
            for target, row in q_values.items():
                for action, v in row.items():
                    rec.log(f"dms/q/{target}/{action}", rr.Scalars(v))
            if changed:
                rec.log("dms/motivation", rr.TextLog(f"{skill.name} ({skill.motivation})"))

        self.tracer.submit(log)

    def close(self) -> None:
        self.store.save(self.dms.q)
        self.store.close()
        self.tracer.close()


def setup(rt: Runtime, conf: DmsConfig) -> DmsService:
    return DmsService(rt, conf)


SPEC = ServiceSpec(name=NAME, summary="drives, wellbeing, motivation and object Q-learning; satisfaction per iteration",
                   config=DmsConfig, setup=setup, nice=5)
