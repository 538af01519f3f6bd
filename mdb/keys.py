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


_PLACEHOLDER = re.compile(r"^<[a-z_]+>$")


def _seg(value: str, what: str) -> str:
    # '*' is allowed where a caller builds a selector (e.g. every robot); '<name>' where
    # shape() writes a key's form for documentation.
    if value in ("*", "**") or (isinstance(value, str) and _PLACEHOLDER.match(value)):
        return value
    return check_segment(value, what)


def shape(builder) -> str:
    """A builder's key form, every segment named: ``shape(stm)`` is ``mdb/<robot>/stm/<model>``."""
    import inspect

    names = list(inspect.signature(builder).parameters)
    return builder(*[f"<{n}>" for n in names])


def selector(builder) -> str:
    """A builder's key form with every named segment a wildcard (for matching)."""
    return re.sub(r"<[a-z_]+>", "*", shape(builder))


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


def stm_ingested(robot: str) -> str:
    """Where the memory says which STM versions include an iteration (StmIngested)."""
    return f"{robot_root(robot)}/memory/ingested"


def ltm(robot: str, model: str) -> str:
    return f"{robot_root(robot)}/ltm/{_seg(model, 'model')}"


def ltm_store(robot: str, model: str) -> str:
    """Where a model may be handed to the LTM to keep (any service or tool; the memory
    stores it if it fits the model)."""
    return f"{ltm(robot, model)}/store"


def model_best(robot: str, model: str, worker: str) -> str:
    return f"{robot_root(robot)}/models/{_seg(model, 'model')}/best/{_seg(worker, 'worker')}"


def model_migrants(robot: str, model: str, worker: str) -> str:
    return (
        f"{robot_root(robot)}/models/{_seg(model, 'model')}/migrants/{_seg(worker, 'worker')}"
    )


def behavior_context(robot: str, behavior: str) -> str:
    """Where the behaviour service publishes (and answers with) the current models that
    the controller islands of ``behavior`` (an id ``b_<actuator>``) evolve in."""
    return f"{robot_root(robot)}/models/{_seg(behavior, 'behavior')}/context"


def island(robot: str, model: str, worker: str = "*") -> str:
    """Liveliness token of an evolver island: siblings of one model find each other here."""
    return f"{robot_root(robot)}/models/{_seg(model, 'model')}/islands/{_seg(worker, 'worker')}"


def alive(robot: str, service: str = "*", instance: str = "*") -> str:
    return f"{robot_root(robot)}/alive/{_seg(service, 'service')}/{_seg(instance, 'instance')}"


def status(robot: str, service: str = "*", instance: str = "*") -> str:
    return f"{robot_root(robot)}/status/{_seg(service, 'service')}/{_seg(instance, 'instance')}"


# --- parsing: the segments of a concrete key, by the shape of its builder ------------------

def _parse(key: str, shape: str) -> list[str]:
    """The ``<...>`` segments of ``key`` per ``shape`` (e.g. ``mdb/<robot>/stm/<model>``)."""
    parts, pattern = str(key).split("/"), shape.split("/")
    if len(parts) != len(pattern) or any(
            p != k for p, k in zip(pattern, parts) if not p.startswith("<")):
        raise KeySegmentError(f"{key!r} is not a key of the form {shape}")
    return [k for p, k in zip(pattern, parts) if p.startswith("<")]


def parse_alive(key: str) -> tuple[str, str, str]:
    """``mdb/<robot>/alive/<service>/<instance>`` -> (robot, service, instance)."""
    robot, service, instance = _parse(key, f"{ROOT}/<robot>/alive/<service>/<instance>")
    return robot, service, instance


def parse_status(key: str) -> tuple[str, str, str]:
    """``mdb/<robot>/status/<service>/<instance>`` -> (robot, service, instance)."""
    robot, service, instance = _parse(key, f"{ROOT}/<robot>/status/<service>/<instance>")
    return robot, service, instance


def parse_stm(key: str) -> str:
    """``mdb/<robot>/stm/<model>`` -> model."""
    return _parse(key, f"{ROOT}/<robot>/stm/<model>")[1]


def parse_ltm(key: str) -> str:
    """``mdb/<robot>/ltm/<model>`` -> model."""
    return _parse(key, f"{ROOT}/<robot>/ltm/<model>")[1]


def parse_ltm_store(key: str) -> str:
    """``mdb/<robot>/ltm/<model>/store`` -> model."""
    return _parse(key, f"{ROOT}/<robot>/ltm/<model>/store")[1]


def parse_model_best(key: str) -> tuple[str, str]:
    """``mdb/<robot>/models/<model>/best/<worker>`` -> (model, worker)."""
    _, model, worker = _parse(key, f"{ROOT}/<robot>/models/<model>/best/<worker>")
    return model, worker


def parse_model_migrants(key: str) -> tuple[str, str]:
    """``mdb/<robot>/models/<model>/migrants/<worker>`` -> (model, worker)."""
    _, model, worker = _parse(key, f"{ROOT}/<robot>/models/<model>/migrants/<worker>")
    return model, worker


def parse_behavior_context(key: str) -> str:
    """``mdb/<robot>/models/<behavior>/context`` -> behavior."""
    return _parse(key, f"{ROOT}/<robot>/models/<behavior>/context")[1]


def parse_island(key: str) -> tuple[str, str]:
    """``mdb/<robot>/models/<model>/islands/<worker>`` -> (model, worker)."""
    _, model, worker = _parse(key, f"{ROOT}/<robot>/models/<model>/islands/<worker>")
    return model, worker
