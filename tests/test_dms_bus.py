"""The DMS as a real process: a satisfaction for every perception's seq, the motivation
state on the bus, bad perceptions rejected, Q tables kept across a restart."""

from __future__ import annotations

import pytest

from mdb import keys
from mdb.messages import Motivation, Perception, Satisfaction, encode
from tests.helpers.bus import AliveWatch, Inbox, publisher, spawn, terminate, wait_status

pytestmark = pytest.mark.integration




def perception(seq, battery):
    return Perception(seq=seq, stamp=seq * 0.8, visible={"ball": True, "dock": False},
                      sensors={"ball_distance": 1.0, "ball_angle": 0.1, "dock_distance": 0.0, "dock_angle": 0.0,
                               "battery": battery, "head_angle": 0.0, "bump": 0.0})


@pytest.mark.parametrize("values", ["q", "drive_model"])
def test_dms_publishes_satisfaction_per_seq_learns_and_keeps_its_q_tables(router, session, tmp_path, values):
    """values = "drive_model": the drive model's runs are kept across the restart too."""
    conf = tmp_path / "dms.toml"
    conf.write_text(f'[dms]\ndb_path = "{tmp_path / "q.sqlite"}"\ndecision_every = 2\nvalues = "{values}"\n')
    watch = AliveWatch(session, keys.alive("aibo"))
    proc = spawn(["run", "dms", "--config", str(conf)], router)
    try:
        watch.wait_join("dms")
        sats = Inbox(session, keys.satisfaction("aibo"), Satisfaction)
        mots = Inbox(session, keys.motivation("aibo"), Motivation)
        pub = publisher(session, keys.perception("aibo"))
        for seq in range(40):  # the battery runs down: energy becomes the dominant drive
            pub.put(encode(perception(seq, battery=1.0 - 0.02 * seq)))
        pub.put(encode(Perception(seq=40, stamp=32.0, sensors={"ball_distance": 1.0})))  # no battery
        assert sats.wait_len(40) and mots.wait_len(40)
        assert [s.seq for s in sats.items] == list(range(40))
        assert all(0.0 <= s.value <= 1.0 for s in sats.items)
        assert mots.items[-1].drives["energy"] == pytest.approx(0.78, abs=1e-6)
        assert set(mots.items[-1].q_values) == {"ball", "dock"}
        st = wait_status(session, "aibo", "dms", lambda st: st.counters.get("rejected", 0) >= 1)
        assert "missing sensors ['battery']" in st.last_error
        # decision_every = 2: each periodic run's ending is counted, by what ended it
        assert st.counters.get("skill_endings.period", 0) >= 1
        updates = st.extra["q_updates"]
        assert updates > 0
        runs = st.extra.get("drive_model_runs")
        assert (runs is None) == (values == "q") and (runs is None or runs > 0)
        assert terminate(proc) == 0
        proc = spawn(["run", "dms", "--config", str(conf)], router)
        watch.wait_join("dms")
        st = wait_status(session, "aibo", "dms", lambda st: True)
        pub.put(encode(perception(41, battery=0.2)))
        st = wait_status(session, "aibo", "dms", lambda st: st.extra.get("q_updates", 0) >= updates)
        assert st.extra["q_updates"] >= updates  # restored, not started from scratch
        if runs is not None:
            assert st.extra["drive_model_runs"] >= runs  # the drive model's runs restored too
    finally:
        terminate(proc)
        watch.close()
