"""The DMS process: perceptions in; the satisfaction of every iteration and the motivation
state out; Q tables and the drive model's runs in SQLite; traces to Rerun; a summary of what
it chose and learned."""

from __future__ import annotations

import json

import rerun as rr

from mdb import keys
from mdb.messages import Motivation, Perception, Satisfaction
from mdb.runtime import Runtime, run_path
from mdb.contract import Port
from mdb.service import ServiceSpec
from mdb.trace import Tracer
from services.dms.core import Dms, DmsConfig, satisfaction
from services.dms.record import DmsRecord, report
from services.dms.store import QStore

NAME = "dms"


class DmsService:
    def __init__(self, rt: Runtime, conf: DmsConfig) -> None:
        self.rt, self.conf = rt, conf
        self.dms = Dms(conf, seed=rt.context.seed_for(NAME, rt.instance))
        path = run_path(rt, conf.db_path, "dms.sqlite", f"dms-{rt.robot}.sqlite")
        self.store = QStore(path)
        if self.store.load(self.dms.q):
            rt.log.info("Q tables restored from %s (%d updates)", path, self.dms.q.updates)
        if self.dms.model is not None and self.store.load_runs(self.dms.model):
            rt.log.info("drive model restored from %s (%s runs)", path,
                        ", ".join(f"{k} {len(v)}" for k, v in self.dms.model.runs.items()))
        self.record = DmsRecord()
        self.needs = sorted({d.sensor for d in conf.drives if d.kind == "deficit"})
        self.tracer = Tracer(rt.recording(f"{NAME}-{rt.instance}"))
        r = rt.robot
        self.sat_pub = rt.publisher(keys.satisfaction(r))
        self.mot_pub = rt.publisher(keys.motivation(r))
        rt.subscribe(keys.perception(r), Perception, self._on_perception)

    def _on_perception(self, p: Perception, key: str) -> None:
        missing = [s for s in self.needs if s not in p.sensors]
        if missing:
            self.rt.reject(key, f"Perception: missing sensors {missing} the drives need")
            return
        updates = self.dms.q.updates
        skill, changed = self.dms.step(p)
        if self.dms.q.updates != updates:
            self.store.save(self.dms.q)
            if self.dms.model is not None:
                self.store.save_runs(self.dms.model)
        if changed:
            self.rt.log.info("iteration %d: skill %s (motivation %s), drives %s", p.seq, skill.name,
                             skill.motivation, {k: round(v, 2) for k, v in self.dms.drives.items()})
            self.rt.count("motivation_changes")
        if self.dms.ended is not None:
            self.rt.count(f"skill_endings.{self.dms.ended[1]}")
        value = satisfaction(skill.motivation, p, self.conf)
        self.sat_pub.put(Satisfaction(seq=p.seq, value=value, motivation=skill.motivation))
        dominant = self.dms.dominant(p.seq)
        self.record.add(self.dms, dominant, skill.name, self.dms.state(p, dominant), p.sensors.get("battery"))
        q_values = self.dms.q_values(p)
        wellbeing = self.dms.wellbeing()
        self.mot_pub.put(Motivation(stamp=p.stamp, seq=p.seq, motivation=skill.motivation, skill=skill.name,
                                    skill_state=self.dms.states[skill.name], drives=dict(self.dms.drives),
                                    wellbeing=wellbeing, q_values=q_values, actuators=dict(skill.actuators)))
        model = self.dms.model
        self.rt.set_status(skill=skill.name, motivation=skill.motivation, wellbeing=wellbeing,
                           drives=dict(self.dms.drives), q_updates=self.dms.q.updates,
                           **({} if model is None else {"drive_model_runs": sum(map(len, model.runs.values()))}))
        drives = dict(self.dms.drives)
        ended = self.dms.ended
        # What the drive model's values say at these drives, once they choose ([dms] values).
        planned = self.dms.model.skill_values(drives, self.dms.at, self.dms.view) if self.dms.planning else {}

        def log(rec: rr.RecordingStream) -> None:
            rec.set_time("iteration", sequence=p.seq)
            for name, v in drives.items():
                rec.log(f"dms/drives/{name}", rr.Scalars(v))
            rec.log("dms/wellbeing", rr.Scalars(wellbeing))
            rec.log("dms/satisfaction", rr.Scalars(value))
            for target, row in q_values.items():
                for action, v in row.items():
                    rec.log(f"dms/q/{target}/{action}", rr.Scalars(v))
            for name, v in planned.items():
                rec.log(f"dms/planned/{name}", rr.Scalars(v))
            if changed:
                rec.log("dms/motivation", rr.TextLog(f"{skill.name} ({skill.motivation})"))
            if ended is not None:
                rec.log("dms/skill_endings", rr.TextLog(f"{ended[0]} ended: {ended[1]}; next {skill.name}"))

        self.tracer.submit(log)

    def summary(self) -> dict:
        out = {"policy": self.conf.policy, **self.record.summary(self.dms)}
        out["learned"] = {"dms": {k: out[k] for k in ("policy", "skills_per_motivation", "wellbeing", "greedy_policy",
                                                      "policy_agreement", "flat_battery_iterations")}}
        out["report"] = report(out)
        return out

    def close(self) -> None:
        self.store.save(self.dms.q)
        if self.dms.model is not None:
            self.store.save_runs(self.dms.model)
        self.store.close()
        self.tracer.close()
        if self.rt.context.run_dir is not None:
            path = self.rt.context.run_dir / f"{self.rt.instance}-summary.json"
            path.write_text(json.dumps(self.summary(), indent=2))


def setup(rt: Runtime, conf: DmsConfig) -> DmsService:
    return DmsService(rt, conf)


PORTS = (
    Port("subscribes", keys.perception, "Perception"),
    Port("publishes", keys.satisfaction, "Satisfaction", note="the satisfaction of seq"),
    Port("publishes", keys.motivation, "Motivation", note="motivation, skill, drives, wellbeing, Q values"),
)

SPEC = ServiceSpec(ports=PORTS, name=NAME,
                   summary="drives, wellbeing, motivation, object Q-learning and a drive model to plan with; "
                           "satisfaction per iteration",
                   config=DmsConfig, setup=setup, nice=5)
