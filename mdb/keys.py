"""The key space of the bus, defined here and nowhere else.

Every key starts with ``mdb/<robot>/`` so that several robots can share one bus. The
README's "Bus contract" table documents who publishes and who listens on each key.
"""

from __future__ import annotations

import re

ROOT = "mdb"

# Segments are plain words: Zenoh reserves '*', '$', '#', '?' and '/' separates chunks.
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+$")


class KeySegmentError(ValueError):
    """A key segment (robot, service, model, worker id) that cannot be part of a key."""


def check_segment(value: str, what: str) -> str:
    """Return ``value`` if it is a valid single key segment, else raise naming ``what``."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise KeySegmentError(
            f"{what} {value!r} is not a valid key segment "
            "(letters, digits, '_', '-', '.' only)"
        )
    return value


def _seg(value: str, what: str) -> str:
    # '*' is allowed where a caller builds a selector (e.g. every robot).
    return value if value in ("*", "**") else check_segment(value, what)


def robot_root(robot: str) -> str:
    return f"{ROOT}/{_seg(robot, 'robot')}"


def perception(robot: str) -> str:
    return f"{robot_root(robot)}/perception"


def action(robot: str) -> str:
    return f"{robot_root(robot)}/action"


def command(robot: str) -> str:
    return f"{robot_root(robot)}/command"


def behavior_current(robot: str) -> str:
    return f"{robot_root(robot)}/behavior/current"


def satisfaction(robot: str) -> str:
    return f"{robot_root(robot)}/satisfaction"


def motivation(robot: str) -> str:
    return f"{robot_root(robot)}/motivation"


def stm(robot: str, model: str) -> str:
    return f"{robot_root(robot)}/stm/{_seg(model, 'model')}"


def stm_version(robot: str, model: str) -> str:
    return f"{stm(robot, model)}/version"


def ltm(robot: str, model: str) -> str:
    return f"{robot_root(robot)}/ltm/{_seg(model, 'model')}"


def ltm_store(robot: str, model: str) -> str:
    """Where evolvers publish candidate models for the LTM to keep."""
    return f"{ltm(robot, model)}/store"


def model_best(robot: str, model: str, worker: str) -> str:
    return f"{robot_root(robot)}/models/{_seg(model, 'model')}/best/{_seg(worker, 'worker')}"


def model_migrants(robot: str, model: str, worker: str) -> str:
    return (
        f"{robot_root(robot)}/models/{_seg(model, 'model')}/migrants/{_seg(worker, 'worker')}"
    )


def island(robot: str, model: str, worker: str = "*") -> str:
    """Liveliness token of an evolver island: siblings of one model find each other here."""
    return f"{robot_root(robot)}/models/{_seg(model, 'model')}/islands/{_seg(worker, 'worker')}"


def alive(robot: str, service: str = "*", instance: str = "*") -> str:
    return f"{robot_root(robot)}/alive/{_seg(service, 'service')}/{_seg(instance, 'instance')}"


def status(robot: str, service: str = "*", instance: str = "*") -> str:
    return f"{robot_root(robot)}/status/{_seg(service, 'service')}/{_seg(instance, 'instance')}"


def last_segment(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def parse_alive(key: str) -> tuple[str, str, str]:
    """``mdb/<robot>/alive/<service>/<instance>`` -> (robot, service, instance)."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "alive":
        raise KeySegmentError(f"{key!r} is not a liveliness key of the form {ROOT}/<robot>/alive/<service>/<instance>")
    return parts[1], parts[3], parts[4]
