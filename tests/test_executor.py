"""The reactive executor and the command mailbox."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mdb.genome import Genome, forward
from mdb.messages import BehaviorCurrent, Command, Perception
from services.robot_gateway.executor import ReactiveExecutor
from services.robot_gateway.mailbox import ANSWERED, CommandMailbox

RANGES = {"angular_speed": (-0.5, 0.5), "linear_speed": (0.0, 0.15)}
DEFAULTS = {"angular_speed": 0.0, "linear_speed": 0.1}
P = Perception(seq=1, stamp=0.0, sensors={"ball_angle": 0.3, "ball_distance": 1.0})


def executor(fallback: str) -> ReactiveExecutor:
    return ReactiveExecutor(RANGES, DEFAULTS, fallback, {"ball_angle", "ball_distance"})


def test_command_is_applied_with_defaults_for_the_rest():
    e = executor("hold")
    assert e.decide(P, Command(seq=1, actuators={"angular_speed": 0.2})) == (
        {"angular_speed": 0.2, "linear_speed": 0.1}, "command")


def test_hold_repeats_the_last_action():
    e = executor("hold")
    e.decide(P, Command(seq=1, actuators={"angular_speed": -0.3}))
    assert e.decide(P, None) == ({"angular_speed": -0.3, "linear_speed": 0.1}, "hold")


def test_stop_stands_still():
    assert executor("stop").decide(P, None) == ({"angular_speed": 0.0, "linear_speed": 0.0}, "stop")


def test_behavior_network_runs_and_is_clipped():
    e = executor("behavior")
    assert e.decide(P, None)[1] == "hold"  # no network yet
    # angular = 10 * ball_angle: 3.0, clipped to 0.5
    g = Genome.from_vector([1, 1], np.array([10.0, 0.0]), activation="tanh", output_activation="linear")
    e.set_behavior(BehaviorCurrent(genome=g, inputs=["ball_angle"], outputs=["angular_speed"], fitness=0.0))
    assert e.decide(P, None) == ({"angular_speed": 0.5, "linear_speed": 0.1}, "behavior")


@pytest.mark.parametrize("actuators, fragment", [
    ({"jump": 1.0}, "unknown actuator 'jump'"),
    ({"angular_speed": 0.9}, "outside the range [-0.5, 0.5]"),
])
def test_bad_commands(actuators, fragment):
    with pytest.raises(ValueError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
        executor("hold").check_command(Command(seq=1, actuators=actuators))


def test_behavior_with_unknown_names_refused():
    g = Genome.random([1, 1], np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown inputs"):
        executor("behavior").set_behavior(
            BehaviorCurrent(genome=g, inputs=["sonar"], outputs=["angular_speed"], fitness=0.0))


def test_mailbox_hands_over_the_right_seq_and_drops_stale_ones():
    box = CommandMailbox()
    box.put(Command(seq=5, actuators={}))
    assert box.take(4, 0.01) is None          # nothing for 4 in time
    assert box.take(5, 0.01).seq == 5
    box.put(Command(seq=5, actuators={}))     # late: seq 5 was acted on
    assert box.stale == 1
    t = threading.Timer(0.05, box.put, args=(Command(seq=6, actuators={}),))
    t.start()
    assert box.take(6, 5.0).seq == 6          # woken by the put, not by the timeout


def test_a_driving_controller_acts_at_once_without_waiting_for_a_command():
    """selection = "evolved": the shipped controller drives, so an iteration does not first
    wait the command timeout. The timeout is a minute: that act() returns within the
    join's 30 s at all shows that it did not wait."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import RobotLink
    from sim.world import World, WorldConfig

    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    link = RobotLink("aibo", robot, lambda p: None, lambda a: None, command_timeout_s=60.0)
    g = Genome.from_vector([1, 1], np.array([1.0, 0.0]), activation="tanh", output_activation="linear")
    link.set_behavior(BehaviorCurrent(genome=g, inputs=["ball_angle"], outputs=["angular_speed"], fitness=0.0,
                                      drives=True))
    with World(WorldConfig()) as world:
        frames = [world.reset(0)]
        frames.append(world.step({"angular_speed": 0.0}))
    result = {}

    def iterations() -> None:
        f = frames[0]
        result["first"] = link.iteration(f.seq, f.time, f.image, f.sensors)
        link.mailbox.put(Command(seq=frames[1].seq, actuators={"angular_speed": 0.1}))  # one already here
        f = frames[1]
        result["second"] = link.iteration(f.seq, f.time, f.image, f.sensors)

    worker = threading.Thread(target=iterations, daemon=True)
    worker.start()
    worker.join(30)
    assert result["first"][1] == "behavior"
    actuators, source = result["second"]
    assert source == "command" and actuators["angular_speed"] == 0.1  # a command already here still wins


def test_in_lockstep_a_driving_controller_waits_for_the_brains_go_ahead():
    """Lockstep keeps the brain's pace even while a shipped controller drives: the link
    waits for the iteration's command, and one naming no actuator lets the controller act."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import RobotLink
    from sim.world import World, WorldConfig

    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    waited = threading.Event()
    perceived: list[Perception] = []
    link = RobotLink("aibo", robot, perceived.append, lambda a: None, lockstep=True,
                     on_wait=lambda seq, s: waited.set())
    g = Genome.from_vector([1, 1], np.array([1.0, 0.0]), activation="tanh", output_activation="linear")
    link.set_behavior(BehaviorCurrent(genome=g, inputs=["ball_angle"], outputs=["angular_speed"], fitness=0.0,
                                      drives=True))
    with World(WorldConfig()) as world:
        f = world.reset(0)
    result = {}
    worker = threading.Thread(target=lambda: result.update(r=link.iteration(f.seq, f.time, f.image, f.sensors)),
                              daemon=True)
    worker.start()
    assert waited.wait(30) and "r" not in result           # it waits for the brain...
    link.mailbox.put(Command(seq=f.seq, actuators={}, by="controller"))
    worker.join(30)
    actuators, source = result["r"]
    assert source == "behavior"                             # ...and then the controller acts
    expected = float(forward(g, np.array([perceived[0].sensors["ball_angle"]], np.float32))[0])
    assert actuators["angular_speed"] == pytest.approx(expected, abs=1e-6)


def _put_when_waiting(box: CommandMailbox, command: Command) -> threading.Thread:
    """Put ``command`` from another thread once ``box`` waits for its seq."""
    def put() -> None:
        while box._waiting != command.seq or box._answer is None:
            threading.Event().wait(0.001)
        box.put(command)
    t = threading.Thread(target=put, daemon=True)
    t.start()
    return t


def test_a_command_that_comes_during_the_wait_is_answered_on_the_putting_thread():
    box, calls = CommandMailbox(), []
    putter = _put_when_waiting(box, Command(seq=3, actuators={"angular_speed": 0.2}))
    result = box.take(3, 5.0, answer=lambda c: calls.append((c.seq, threading.current_thread())))
    putter.join(30)
    assert result is ANSWERED and calls == [(3, putter)]
    box.put(Command(seq=3, actuators={}))      # a duplicate after the answer: stale, not answered again
    assert box.stale == 1 and len(calls) == 1


def test_a_command_already_there_or_too_late_is_not_answered_inline():
    box, calls = CommandMailbox(), []
    box.put(Command(seq=1, actuators={}))
    assert box.take(1, 5.0, answer=calls.append).seq == 1       # already here: returned, not answered
    assert box.take(2, 0.01, answer=calls.append) is None       # deadline: the waiter decides
    box.put(Command(seq=2, actuators={}))                       # late
    assert calls == [] and box.stale == 1


def test_an_inline_answer_that_fails_is_raised_in_the_waiting_thread():
    box = CommandMailbox()

    def broken(command: Command) -> None:
        raise ConnectionResetError("robot gone")
    putter = _put_when_waiting(box, Command(seq=7, actuators={}))
    with pytest.raises(ConnectionResetError, match="robot gone"):
        box.take(7, 5.0, answer=broken)
    putter.join(30)
    assert box.take(8, 0.0) is None            # the mailbox goes on with the next seq


def test_the_link_sends_a_timely_command_from_the_bus_thread_before_publishing_it():
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import RobotLink
    from sim.world import World, WorldConfig

    events = []
    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    link = RobotLink("aibo", robot, lambda p: None, lambda a: events.append(("published", a.source)),
                     command_timeout_s=5.0)
    with World(WorldConfig()) as world:
        f = world.reset(0)
    putter = _put_when_waiting(link.mailbox, Command(seq=f.seq, actuators={"angular_speed": 0.1}))

    def send(actuators, source) -> None:
        events.append(("sent", source, actuators["angular_speed"], threading.current_thread()))
    actuators, source = link.iteration(f.seq, f.time, f.image, f.sensors, send=send)
    putter.join(30)
    assert (source, actuators["angular_speed"]) == ("command", 0.1)
    assert events == [("sent", "command", 0.1, putter), ("published", "command")]   # published after, by the waiter

    # No command in time: the connection thread falls back and sends it itself.
    events.clear()
    link.timeout_s = 0.01
    actuators, source = link.iteration(f.seq + 1, f.time, f.image, f.sensors, send=send)
    assert events[0][:2] == ("sent", source) and events[0][3] is threading.current_thread()
    assert source != "command" and link.snapshot()["commanded"] == 1


def test_a_go_ahead_that_overtakes_its_controller_waits_for_it():
    """Commands and controllers come on two keys, on two callback threads: a go-ahead
    naming controller v2 that arrives while v1 is installed is held until v2 arrives (or
    is refused), so the same decisions give the same actions whatever the bus's timing."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import RobotLink
    from sim.world import World, WorldConfig

    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    perceived: list[Perception] = []
    link = RobotLink("aibo", robot, perceived.append, lambda a: None, lockstep=True)

    def controller(gain: float, version: int, inputs=("ball_angle",)) -> BehaviorCurrent:
        g = Genome.from_vector([1, 1], np.array([gain, 0.0]), activation="tanh", output_activation="linear")
        return BehaviorCurrent(genome=g, inputs=list(inputs), outputs=["angular_speed"], fitness=0.0,
                               drives=True, version=version)

    link.set_behavior(controller(1.0, 1))
    with World(WorldConfig()) as world:
        frames = [world.reset(0)]
        frames.append(world.step({"angular_speed": 0.0}))
    results: list[tuple[dict, str]] = []

    def iterate(f) -> threading.Thread:
        t = threading.Thread(target=lambda: results.append(link.iteration(f.seq, f.time, f.image, f.sensors)),
                             daemon=True)
        t.start()
        return t

    worker = iterate(frames[0])
    link.put_command(Command(seq=frames[0].seq, actuators={}, by="controller", behavior_version=2))
    assert not link.mailbox.has(frames[0].seq) and not results     # held: v2 is not here yet
    link.set_behavior(controller(-1.0, 2))
    worker.join(30)
    angle = perceived[0].sensors["ball_angle"]
    expected = float(forward(controller(-1.0, 2).genome, np.array([angle], np.float32))[0])
    assert results[0][1] == "behavior" and results[0][0]["angular_speed"] == pytest.approx(expected, abs=1e-6)

    # A controller that is refused still lets its go-ahead go on, with the one installed.
    worker = iterate(frames[1])
    link.put_command(Command(seq=frames[1].seq, actuators={}, by="controller", behavior_version=3))
    with pytest.raises(ValueError, match="unknown inputs"):
        link.set_behavior(controller(5.0, 3, inputs=("no_such_sensor",)))
    worker.join(30)
    angle = perceived[1].sensors["ball_angle"]
    expected = float(forward(controller(-1.0, 2).genome, np.array([angle], np.float32))[0])
    assert results[1][0]["angular_speed"] == pytest.approx(expected, abs=1e-6)


def test_go_aheads_for_a_controller_that_never_comes_are_held_in_bounded_number():
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import HELD_MAX, RobotLink

    link = RobotLink("aibo", load_robot(resolve_path("deploy/robots/aibo.toml")), lambda p: None, lambda a: None,
                     lockstep=True)
    for seq in range(3 * HELD_MAX):
        link.put_command(Command(seq=seq, actuators={}, by="controller", behavior_version=10**6))
    assert len(link._held) == HELD_MAX and link._held[-1].seq == 3 * HELD_MAX - 1
    assert not link.mailbox.has(3 * HELD_MAX - 1)


def test_a_go_ahead_naming_a_negative_controller_version_is_refused():
    with pytest.raises(ValueError, match="behavior_version"):
        Command(seq=1, actuators={}, behavior_version=-1)


def test_the_perception_reports_the_action_applied_in_the_iteration_before():
    """previous_<actuator>: the defaults before the first action, then what the link
    applied (its command), or what an evaluation reports it drove the robot with."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import RobotLink
    from sim.world import World, WorldConfig

    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    perceived: list[Perception] = []
    link = RobotLink("aibo", robot, perceived.append, lambda a: None, command_timeout_s=60.0)
    with World(WorldConfig()) as world:
        f = world.reset(0)
        link.put_command(Command(seq=f.seq, actuators={"angular_speed": 0.25}))
        assert link.iteration(f.seq, f.time, f.image, f.sensors)[0]["angular_speed"] == 0.25
        f = world.step({"angular_speed": 0.25})
        link.put_command(Command(seq=f.seq, actuators={"angular_speed": -0.1}))
        link.iteration(f.seq, f.time, f.image, f.sensors)
        link.applied({"angular_speed": 0.05})
        f = world.step({"angular_speed": 0.05})
        link.sense(f.seq, f.time, f.image, f.sensors)
    previous = [(p.sensors["previous_angular_speed"], p.sensors["previous_linear_speed"]) for p in perceived]
    assert previous == [(0.0, 0.1), (0.25, 0.1), (0.05, 0.1)]
