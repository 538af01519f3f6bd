"""The reactive executor and the command mailbox."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mdb.genome import Genome
from mdb.messages import BehaviorCurrent, Command, Perception
from services.robot_gateway.executor import ReactiveExecutor
from services.robot_gateway.mailbox import CommandMailbox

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
    wait the command timeout. The link is in lockstep (it would wait for a command
    forever): that act() returns at all shows that it did not wait."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.link import RobotLink
    from sim.world import World, WorldConfig

    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    link = RobotLink("aibo", robot, lambda p: None, lambda a: None, lockstep=True)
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
