"""Automatic model division (seed 000, section III.3): which models exist and what they see.

Independent sensor groups give separate world models with one output each: every
coloured target of the robot is a group (``<target>_distance``, ``<target>_angle``), so
for the AIBO the world models are ball distance(t+1) and ball angle(t+1) from (ball
distance, ball angle, angular speed)(t), and the same for the dock. With
``group_models = true`` a group is instead one world model with an output per sensor
(the paper's other division: ``w_ball`` predicts ball distance and angle at once), for
robots whose groups are not single values. Each internal sensor
(``internal = true`` in the robot file, e.g. battery) gets an internal model from itself
and the action. With ``previous_actions`` the world models read the actions of the
iteration before as well. One satisfaction model maps the world models' outputs (at t+1) to the
satisfaction at t+1. An experiment can override any of this with explicit model lists.

A sample enters a model's STM only when its inputs are valid: for a group's sensors that
means the target was visible at t (and at t+1 for its target). Values are normalized to
[-1, 1] with the configured ranges so that every model sees the same scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from typing import Literal

import numpy as np

from mdb.config import Config
from mdb.keys import check_segment
from mdb.robot_config import RobotConfig, previous_action

SATISFACTION = "satisfaction"
ModelKind = Literal["world", "internal", "satisfaction"]


class ModelOverride(Config):
    """One model given explicitly in the experiment file."""

    id: str
    kind: ModelKind
    inputs: list[str]
    target: str = ""            # the one sensor it predicts ...
    outputs: list[str] = []     # ... or several (a group model); exactly one of the two

    def __post_init__(self) -> None:
        check_segment(self.id, "id")
        if bool(self.target) == bool(self.outputs):
            raise ValueError(f"models[{self.id!r}]: give either target or outputs")
        if self.kind == "satisfaction" and len(self.outputs) > 1:
            raise ValueError(f"models[{self.id!r}]: a satisfaction model has one output")


class DivisionConfig(Config):
    action_inputs: list[str] = []          # [] = every actuator of the robot
    groups: list[list[str]] = []           # [] = one group per coloured target
    group_models: bool = False             # one world model per group, one output per sensor
    targets: list[str] = []                # [] = every target of the robot; else only these
    internal: bool = True                  # internal models for internal sensors
    satisfaction_inputs: list[str] = []    # [] = every world-model output
    # Per motivation, the satisfaction inputs its satisfaction model reads: the others are
    # held at 0 (mid-range) in the samples taken under it and in what the behaviour
    # imagines with its model, so that a handful of samples is fitted on the target that
    # satisfies the motivation, not on whatever else varied with them (the ball's inputs
    # under energy). A motivation not listed reads every input.
    satisfaction_inputs_by_motivation: dict[str, list[str]] = {}
    # Satisfaction inputs whose sign the satisfaction does not depend on (a target's bearing,
    # when it satisfies as much on either side): the satisfaction model reads their magnitude
    # (|x|, normalized), in its samples and wherever it is asked. A mirror image in the data
    # only says so after enough samples; the fold says it to the network: from its first
    # samples a sign-blind model can fit a rise towards the centre with one weight, where a
    # model of the signed bearing needs two hidden units for it and had found the rise in
    # the distance that changed with it (README, "Learning").
    satisfaction_even: list[str] = []
    # True: a satisfaction sample needs its inputs' targets in view. False: every sample
    # counts (give the model the <target>_visible flags as inputs, then it can tell).
    satisfaction_gating: bool = True
    models: list[ModelOverride] = []       # non-empty: exactly these models, nothing automatic
    ranges: dict[str, list[float]] = {}    # per sensor [low, high], overriding the robot file
    # Per sensor, the largest change one iteration can make (real units). A sample whose
    # target jumps more was not caused by the action (the teacher moved the ball) and is
    # kept out of that world model's STM.
    max_change: dict[str, float] = {}
    satisfaction_range: tuple[float, float] = (0.0, 1.0)
    # The world models also read the actions of the iteration before (the gateway's
    # previous_<actuator>): a legged body still answers its last command, so what a turn
    # does to a target's bearing depends on the turn before it too.
    previous_actions: bool = False
    # Sensors whose world or internal model predicts their change over the iteration
    # (normalized units: value at t+1 minus value at t) instead of their value at t+1; the
    # imagination adds the change to the perceived value. A young model fitted on a few
    # samples then errs by the change's scale, not by the sensor's: one that predicts its
    # STM's mean bearing wherever the target is turned the robot away from a dock it saw.
    predict_change: list[str] = []


@dataclass(frozen=True)
class ModelSpec:
    """One model: its inputs at t, the sensors it predicts at t+1 (its outputs; one, or a
    group's), and when a sample is valid."""

    id: str
    kind: ModelKind
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    # Targets whose visibility gates the sample: (at t, at t+1).
    needs_visible_t: tuple[str, ...]
    needs_visible_t1: tuple[str, ...]
    # The outputs it predicts as their change since t (DivisionConfig.predict_change); each
    # is also an input, so the value at t is known wherever the model is asked.
    predicts_change: tuple[str, ...] = ()

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)

    @property
    def target(self) -> str:
        """The one sensor a single-output model predicts."""
        if len(self.outputs) != 1:
            raise ValueError(f"model {self.id} predicts {len(self.outputs)} sensors, not one")
        return self.outputs[0]


@dataclass
class Division:
    models: dict[str, ModelSpec]
    ranges: dict[str, tuple[float, float]]
    actions: tuple[str, ...]
    max_change: dict[str, float] = field(default_factory=dict)
    # Per motivation, 1 for each satisfaction input its model reads and 0 for those held
    # at 0 (DivisionConfig.satisfaction_inputs_by_motivation); a motivation not here reads all.
    satisfaction_masks: dict[str, np.ndarray] = field(default_factory=dict)
    # Per satisfaction input, whether the model reads its magnitude (DivisionConfig.satisfaction_even).
    satisfaction_folds: np.ndarray | None = None

    def mirror_signs(self, names: list[str], key: str = "satisfaction_mirror") -> np.ndarray:
        """Per satisfaction input, -1 if it is one of ``names`` (negated in a sample's mirror
        image, or read as its magnitude) and 1 otherwise; ``ValueError`` naming ``key`` and an
        input the satisfaction model does not read or whose range is not symmetric about 0."""
        sat = _satisfaction_spec(self.models)
        if sat is None:
            raise ValueError(f"{key}: the division has no satisfaction model")
        for name in names:
            if name not in sat.inputs:
                raise ValueError(f"{key}: {name!r} is not an input of the satisfaction model "
                                 f"{list(sat.inputs)}")
            self._check_symmetric(key, name, "a mirrored input" if key == "satisfaction_mirror"
                                 else "an input read as its magnitude")
        return np.array([-1.0 if n in names else 1.0 for n in sat.inputs], np.float32)

    def _check_symmetric(self, key: str, name: str, what: str) -> None:
        """A mirror image negates ``name`` in normalized units: its range must be symmetric."""
        lo, hi = self.ranges[name]
        if not math.isclose(lo, -hi, abs_tol=1e-9):
            raise ValueError(f"{key}: the range of {name!r} is [{lo}, {hi}]; {what} "
                             "needs one symmetric about 0 (set it in [division] ranges)")

    def world_mirror_signs(self, names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per world or internal model that reads one of ``names`` (sensors and actions whose
        sign flips in the mirror image of the robot's world: the target's bearing and the
        turn; an action's ``previous_<actuator>`` with it), the signs of its inputs and of
        its outputs in a sample's mirror image;
        ``ValueError`` naming a name no such model reads or predicts, or one whose range is
        not symmetric about 0."""
        dynamics = [s for s in self.models.values() if s.kind in ("world", "internal")]
        known = {n for s in dynamics for n in (*s.inputs, *s.outputs)}
        for name in names:
            if name not in known:
                raise ValueError(f"world_mirror: {name!r} is no input or output of a world or internal model "
                                 f"(expected one of {sorted(known)})")
            self._check_symmetric("world_mirror", name, "a mirrored value")
        # A mirrored action's value of the iteration before is mirrored with it.
        names = [*names, *(previous_action(n) for n in names if n in self.actions)]
        sign = lambda ns: np.array([-1.0 if n in names else 1.0 for n in ns], np.float32)  # noqa: E731
        return {s.id: (sign(s.inputs), sign(s.outputs)) for s in dynamics if any(n in names for n in s.inputs)}

    def mask_satisfaction(self, x: np.ndarray, motivation: str) -> np.ndarray:
        """``x`` (satisfaction-model inputs, normalized: one row or a matrix) as the model
        of ``motivation`` reads it: the inputs it does not read set to 0."""
        mask = self.satisfaction_masks.get(motivation)
        return x if mask is None else (x * mask).astype(x.dtype, copy=False)

    def satisfaction_input(self, x: np.ndarray, motivation: str) -> np.ndarray:
        """``x`` (satisfaction-model inputs, normalized: one row or a matrix) as the model of
        ``motivation`` reads it: masked (:meth:`mask_satisfaction`), and the inputs of
        ``satisfaction_even`` as their magnitude. What the memory stores and what the
        behaviour asks both pass through here."""
        x = self.mask_satisfaction(x, motivation)
        if self.satisfaction_folds is None:
            return x
        return np.where(self.satisfaction_folds, np.abs(x), x).astype(x.dtype, copy=False)

    def behaviors(self) -> dict[str, tuple[int, int]]:
        """Each actuator's behaviour id in the LTM -> (inputs, outputs) of its controller:
        a controller reads what the satisfaction model reads (normalized) and drives one
        actuator."""
        sat = _satisfaction_spec(self.models)
        if sat is None:
            return {}
        return {behavior_id(a): (len(sat.inputs), 1) for a in self.actions}

    def normalize(self, name: str, value: float) -> float:
        lo, hi = self.ranges[name]
        return float(np.clip(2.0 * (value - lo) / (hi - lo) - 1.0, -1.0, 1.0))

    def denormalize(self, name: str, value):
        """From the models' [-1, 1] back to the sensor's units (a number or an array)."""
        lo, hi = self.ranges[name]
        out = lo + (value + 1.0) * (hi - lo) / 2.0
        return out if isinstance(out, np.ndarray) else float(out)


def check_division(robot_config: str, conf: DivisionConfig) -> Division:
    """The division of the robot of the file ``robot_config``, or ``ValueError`` naming the
    [division] key it cannot have: what a service checks before it opens the bus."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot

    try:
        return divide(load_robot(resolve_path(robot_config)), conf)
    except ValueError as exc:
        raise ValueError(f"[division] {exc}") from None


def _satisfaction_spec(models: dict[str, ModelSpec]) -> ModelSpec | None:
    return next((s for s in models.values() if s.kind == "satisfaction"), None)


def behavior_id(actuator: str) -> str:
    """The LTM's name for the evolved behaviours that drive ``actuator`` (models are
    ``w_``, ``i_`` and ``s_``)."""
    return f"b_{actuator}"


def is_behavior_id(model: str) -> bool:
    """Whether ``model`` names evolved behaviours (``b_<actuator>``), not a model."""
    return model.startswith("b_")


def _target_of(sensor: str, targets: list[str]) -> str | None:
    for t in targets:
        if sensor in (f"{t}_distance", f"{t}_angle"):
            return t
    return None


def divide(robot: RobotConfig, conf: DivisionConfig = DivisionConfig()) -> Division:
    """The models of ``robot`` per the automatic division (or the experiment's override)."""
    ranges = dict(robot.perception_ranges())
    ranges.update(robot.actuator_ranges())
    ranges[SATISFACTION] = tuple(conf.satisfaction_range)
    for name, (lo, hi) in conf.ranges.items():
        if not lo < hi:
            raise ValueError(f"ranges[{name!r}]: low must be below high, got [{lo}, {hi}]")
        ranges[name] = (lo, hi)
    actions = tuple(conf.action_inputs or [a.name for a in robot.actuators])
    for a in actions:
        if a not in robot.actuator_ranges():
            raise ValueError(f"action_inputs: {a!r} is not an actuator of the robot")
    all_targets = [t.name for t in robot.targets]
    targets = conf.targets or all_targets
    for t in targets:
        if t not in all_targets:
            raise ValueError(f"targets: {t!r} is not a target of the robot ({all_targets})")
    known = set(ranges)
    models: dict[str, ModelSpec] = {}

    def add(spec: ModelSpec) -> None:
        for name in (*spec.inputs, *spec.outputs):
            if name not in known:
                raise ValueError(f"models[{spec.id!r}]: unknown sensor {name!r}")
        models[spec.id] = spec

    if conf.models and conf.previous_actions:
        raise ValueError("previous_actions: with explicit models, list the previous_<actuator> a model reads "
                         "in its inputs instead")
    if conf.models:
        for m in conf.models:
            vis_t = tuple(sorted({t for n in m.inputs if (t := _target_of(n, all_targets))}))
            outputs = tuple(m.outputs) if m.outputs else (m.target,)
            vis_t1 = tuple(sorted({t for n in outputs if (t := _target_of(n, all_targets))}))
            if m.kind == "satisfaction":  # inputs are predictions of t+1
                vis_t1, vis_t = tuple(sorted(set(vis_t) | set(vis_t1))), ()
            add(ModelSpec(m.id, m.kind, tuple(m.inputs), outputs, vis_t, vis_t1))
        return _division(models, ranges, actions, conf)

    groups = conf.groups or [[f"{t}_distance", f"{t}_angle"] for t in targets]
    world_actions = (*actions, *(previous_action(a) for a in actions)) if conf.previous_actions else actions
    world_outputs: list[str] = []
    of_group = [tuple(sorted({t for n in group if (t := _target_of(n, all_targets))})) for group in groups]
    for group, group_targets in zip(groups, of_group):
        if conf.group_models:
            # Named after its target when no other group shares that target.
            alone = len(group_targets) == 1 and of_group.count(group_targets) == 1
            name = group_targets[0] if alone else "_".join(group)
            add(ModelSpec(f"w_{name}", "world", (*group, *world_actions), tuple(group), group_targets, group_targets))
        else:
            for sensor in group:
                add(ModelSpec(f"w_{sensor}", "world", (*group, *world_actions), (sensor,), group_targets,
                              group_targets))
        world_outputs.extend(group)
    if conf.internal:
        for sensor in robot.internal_sensors():
            add(ModelSpec(f"i_{sensor}", "internal", (sensor, *actions), (sensor,), (), ()))
    sat_inputs = tuple(conf.satisfaction_inputs or world_outputs)
    sat_targets = tuple(sorted({t for n in sat_inputs if (t := _target_of(n, all_targets))}))
    if not conf.satisfaction_gating:
        sat_targets = ()
    add(ModelSpec("s_satisfaction", "satisfaction", sat_inputs, (SATISFACTION,), (), sat_targets))
    for name in conf.max_change:
        if name not in known:
            raise ValueError(f"max_change: unknown sensor {name!r}")
    return _division(models, ranges, actions, conf)


def _division(models: dict[str, ModelSpec], ranges: dict[str, tuple[float, float]], actions: tuple[str, ...],
              conf: DivisionConfig) -> Division:
    division = Division(_with_change(models, conf), ranges, actions, dict(conf.max_change),
                        _satisfaction_masks(models, conf))
    if conf.satisfaction_even:
        division.satisfaction_folds = division.mirror_signs(conf.satisfaction_even, "satisfaction_even") < 0
    return division


def _with_change(models: dict[str, ModelSpec], conf: DivisionConfig) -> dict[str, ModelSpec]:
    """``models`` with each world or internal model's outputs of ``conf.predict_change``
    marked; ``ValueError`` naming a sensor no such model both predicts and reads."""
    dynamics = [s for s in models.values() if s.kind in ("world", "internal")]
    for name in conf.predict_change:
        if not any(name in s.outputs and name in s.inputs for s in dynamics):
            predicted = sorted({n for s in dynamics for n in s.outputs if n in s.inputs})
            raise ValueError(f"predict_change: {name!r} is not a sensor a world or internal model predicts "
                             f"from its own value (expected one of {predicted})")
    return {m: replace(s, predicts_change=tuple(n for n in s.outputs if n in conf.predict_change))
            if s.kind in ("world", "internal") else s for m, s in models.items()}


def _satisfaction_masks(models: dict[str, ModelSpec], conf: DivisionConfig) -> dict[str, np.ndarray]:
    if not conf.satisfaction_inputs_by_motivation:
        return {}
    sat = _satisfaction_spec(models)
    if sat is None:
        raise ValueError("satisfaction_inputs_by_motivation: the division has no satisfaction model")
    masks = {}
    for motivation, names in conf.satisfaction_inputs_by_motivation.items():
        where = f"satisfaction_inputs_by_motivation[{motivation!r}]"
        unknown = [n for n in names if n not in sat.inputs]
        if unknown:
            raise ValueError(f"{where}: {unknown} are not inputs of the satisfaction model {list(sat.inputs)}")
        if not names:
            raise ValueError(f"{where}: give at least one input (leave the motivation out to read them all)")
        masks[motivation] = np.array([1.0 if n in names else 0.0 for n in sat.inputs], np.float32)
    return masks
