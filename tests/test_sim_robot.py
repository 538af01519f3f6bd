"""The simulated robot's processor against the real TCP server (no bus): how it numbers
its frames when it is started again while the gateway runs."""

from __future__ import annotations

from mdb.config import resolve_path
from mdb.robot_config import load_robot
from services.robot_gateway import server as srv
from sim.robot import SimConfig, SimRobot


class _RecordingLink:
    def __init__(self) -> None:
        self.seqs: list[int] = []

    def iteration(self, seq, stamp, image, sensors, send=None):
        self.seqs.append(seq)
        return {"angular_speed": 0.1, "linear_speed": 0.1}, "command"

    def detach(self) -> None:
        pass


def test_a_restarted_simulator_goes_on_from_the_gateways_next_seq():
    link, errors = _RecordingLink(), []
    server = srv.GatewayServer(load_robot(resolve_path("deploy/robots/aibo.toml")), lambda r: link,
                               lambda who, e: errors.append(e), port=0).start()
    try:
        config = SimConfig(port=server.address[1], iterations=3, seed=0)
        summaries = []
        for _ in range(2):                  # the second: a supervisor's restart, a new world from iteration 0
            robot = SimRobot(config)
            try:
                summaries.append(robot.run())
            finally:
                robot.close()
        first, second = summaries
    finally:
        server.close()
    assert errors == []
    assert link.seqs == [0, 1, 2, 3, 4, 5]
    assert first["iterations"] == second["iterations"] == 3
    assert second["action_sources"] == {"command": 3}


class _BrokenLink(_RecordingLink):
    def iteration(self, seq, stamp, image, sensors, send=None):
        super().iteration(seq, stamp, image, sensors)
        raise RuntimeError("a defect in the brain's link")


def test_a_gateway_that_drops_the_robot_at_once_is_retried_with_back_off():
    """Connections that are accepted and then lost before any answer are retried after a
    growing pause, not in a tight loop (which filled the memory of a test run)."""
    link = _BrokenLink()
    server = srv.GatewayServer(load_robot(resolve_path("deploy/robots/aibo.toml")), lambda r: link,
                               lambda who, e: None, port=0).start()
    robot = SimRobot(SimConfig(port=server.address[1], iterations=3, seed=0))
    pauses: list[float] = []

    def wait(timeout: float) -> bool:   # the robot's pauses, recorded; stopped after six
        pauses.append(timeout)
        if len(pauses) == 6:
            robot.stop.set()
        return robot.stop.is_set()
    robot.stop.wait = wait
    try:
        robot.run()
    finally:
        robot.close()
        server.close()
    assert pauses[:6] == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
    assert len(link.seqs) == 7 and set(link.seqs) == {0}   # the same frame, resent each time


class _StoppingLink(_RecordingLink):
    """Asks the robot to stop (as a signal would) once it has acted ``after`` times."""

    def __init__(self, after: int) -> None:
        super().__init__()
        self.after, self.robot = after, None

    def iteration(self, seq, stamp, image, sensors, send=None):
        if len(self.seqs) + 1 == self.after:
            self.robot.stop.set()
        return super().iteration(seq, stamp, image, sensors, send)


def test_the_oracle_comparison_follows_a_run_that_ended_but_not_one_that_was_stopped():
    """A stopped robot ends at once: the launcher kills what has not stopped within its
    stop timeout, and the oracle's drive through the run could outlast it and lose the
    summary. A run that reaches its iterations is compared with the oracle."""
    link = _StoppingLink(after=3)
    server = srv.GatewayServer(load_robot(resolve_path("deploy/robots/aibo.toml")), lambda r: link,
                               lambda who, e: None, port=0).start()
    try:
        summaries = {}
        for name, iterations in (("stopped", 0), ("ended", 2)):
            robot = SimRobot(SimConfig(port=server.address[1], iterations=iterations, seed=0, oracle_reference=True))
            link.robot, link.seqs = robot, []
            try:
                summaries[name] = robot.run()
            finally:
                robot.close()
    finally:
        server.close()
    assert summaries["stopped"]["iterations"] == 3 and "oracle_catches" not in summaries["stopped"]
    assert summaries["ended"]["iterations"] == 2 and isinstance(summaries["ended"]["oracle_catches"], list)
