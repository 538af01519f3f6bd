"""Acting by imagination (seed 000, II.B): every candidate action is applied in the
current world and internal models, the satisfaction model scores the predicted
perceptions, and the best candidate wins.

All model inputs and outputs are in the memory's normalized units ([-1, 1] with the
configured ranges); the division says which sensors each model reads and predicts.
Sensors no model predicts (or whose model cannot run because its target is not seen)
are assumed unchanged. A model that predicts a sensor's change (``[division]
predict_change``) has the change added to the perceived value.

With ``clamp_to_support`` a world or internal model is asked only about situations like
those it was fitted on: each of its sensor inputs is clamped to the range that input spans
in the model's newest STM snapshot. A network's answer beyond its samples is arbitrary,
and a robot whose arena rarely lets the teacher place the ball far away had a bearing
model fitted up to 1.1 m that, asked about a ball at 1.4 m, predicted it centred whatever
the turn (and the robot did not turn); clamped, it answers as for the farthest ball it has
seen. The actions are not clamped: candidates beyond the turns the STM holds would all be
imagined alike, and the gentlest would win every such tie (measured: clamping the turn
too, 13.3 iterations per catch and 3 of 12 seeds falling back, against 12.7 and 1 of 12
with the sensors alone). Controllers evolved by the controller islands are imagined with the
same clamp (:mod:`mdb.controllers`).

``clamp_satisfaction`` does the same for the satisfaction model, on the inputs it names
(their range in the satisfaction model's newest STM snapshot). A young satisfaction STM
holds the ball at about one distance (the few iterations since the teacher placed it), and
a network fitted on a line of samples answers anything off it: on held-out seed 203 of
bench/learning.py, the satisfaction model of k = 5 had seen the ball at 0.72-0.82 m only,
and for a ball at 0.3 m it rose with the bearing (0.41 at -0.5 rad, 0.50 at +0.4: the
ball to one side best), so the robot turned the ball away as it came near (competence
0.61; the true satisfaction function on the same world models: 1.01). Clamped along the
distance, it is asked as for the nearest ball it has seen (0.72 m), where it peaks dead
ahead (0.78, falling to 0.73 at +-0.5 rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdb.controllers import advance, satisfaction_support, within_support
from mdb.division import Division, ModelSpec
from mdb.genome import forward
from mdb.messages import Perception
from services.behavior.models import CurrentModels


@dataclass
class Imagined:
    actions: np.ndarray            # (K,) candidate values of the actuator
    satisfaction: np.ndarray       # (K,) predicted, in the satisfaction's own units
    predicted: dict[str, np.ndarray]  # sensor -> (K,) predicted values, real units

    @property
    def best(self) -> int:
        # Ties go to the gentlest action.
        order = np.lexsort((np.abs(self.actions), -self.satisfaction))
        return int(order[0])


class Imagination:
    def __init__(self, division: Division, models: CurrentModels, actuator: str,
                 clamp_to_support: bool = False, clamp_satisfaction: frozenset[str] = frozenset(),
                 clamp_predictions: bool = False) -> None:
        self.division, self.models, self.actuator = division, models, actuator
        self.clamp_to_support = clamp_to_support
        self.clamp_predictions = clamp_predictions
        self.clamp_satisfaction = frozenset(clamp_satisfaction)
        specs = list(division.models.values())
        self.dynamics = [s for s in specs if s.kind in ("world", "internal")]
        # Per world or internal model, which of its inputs are sensors (clamped) and not actions.
        self._sensor_inputs = {s.id: np.array([n not in division.actions for n in s.inputs]) for s in self.dynamics}
        self.satisfaction = next((s for s in specs if s.kind == "satisfaction"), None)

    def _inputs(self, spec: ModelSpec, sensors: dict[str, np.ndarray], actions: np.ndarray,
                other_actions: dict[str, float]) -> np.ndarray:
        cols = []
        for name in spec.inputs:
            if name == self.actuator:
                cols.append(np.array([self.division.normalize(name, a) for a in actions]))
            elif name in self.division.actions:
                cols.append(np.full(len(actions), self.division.normalize(name, other_actions.get(name, 0.0))))
            else:
                cols.append(np.array([self.division.normalize(name, v) for v in np.broadcast_to(sensors[name], actions.shape)]))
        return np.stack(cols, axis=1).astype(np.float32)

    def _supported(self, spec: ModelSpec, x: np.ndarray) -> np.ndarray:
        """``x`` with each sensor input clamped to its range in the model's newest STM
        snapshot (unchanged without the option or before the first snapshot)."""
        stm = self.models.slots[spec.id].x
        if not self.clamp_to_support or stm.shape[0] == 0 or stm.shape[1] != x.shape[1]:
            return x
        return within_support(x, stm.min(0), stm.max(0), ~self._sensor_inputs[spec.id])

    def _within_targets(self, spec: ModelSpec, y: np.ndarray) -> np.ndarray:
        """``y`` (a world or internal model's outputs, normalized) with each output clamped to
        the range of its targets in the model's newest STM snapshot (a change, where the model
        predicts one): a model fitted on a sample or two answers a turn it never saw with
        whatever its network extrapolates to, which can be more than one iteration's walk
        (unchanged without the option or before the first snapshot)."""
        stm = self.models.slots[spec.id].y
        if not self.clamp_predictions or stm.shape[0] == 0 or stm.shape[1] != y.shape[1]:
            return y
        return np.clip(y, stm.min(0), stm.max(0))

    def bearings(self) -> list[str]:
        """The targets' bearings (``<target>_angle``) the satisfaction model reads under its
        motivation and a world model predicts: where the search looks for its target."""
        if self.satisfaction is None:
            return []
        mask = self.division.satisfaction_masks.get(self.motivation)
        predicted = {n for s in self.dynamics for n in s.outputs}
        return [n for i, n in enumerate(self.satisfaction.inputs)
                if n.endswith("_angle") and n in predicted and (mask is None or mask[i])]

    def ready(self) -> bool:
        """There is a satisfaction model to imagine with (its target may still be out of view)."""
        return self.satisfaction is not None and self.models.get(self.satisfaction.id) is not None

    def imagine(self, p: Perception, actions: np.ndarray, other_actions: dict[str, float]) -> Imagined | None:
        """Predicted satisfaction of each candidate, or None when the models cannot tell
        (a model missing, or the satisfaction's target not in view)."""
        if not self.ready():
            return None
        now = {k: np.full(len(actions), v) for k, v in p.sensors.items()}
        predicted = dict(now)
        for spec in self.dynamics:
            genome = self.models.get(spec.id)
            if genome is None or not all(p.visible.get(t, False) for t in spec.needs_visible_t):
                continue
            try:
                x = self._supported(spec, self._inputs(spec, now, actions, other_actions))
                y = self._within_targets(spec, forward(genome, x))
            except KeyError:
                return None
            for j, name in enumerate(spec.outputs):   # one sensor, or a group model's several
                changes = name in spec.predicts_change   # then it reads the sensor: p has it
                perceived = self.division.normalize(name, p.sensors[name]) if changes else 0.0
                out = advance(perceived, np.clip(y[:, j], -1, 1), changes)
                predicted[name] = self.division.denormalize(name, out)
        if not all(p.visible.get(t, False) for t in self.satisfaction.needs_visible_t1):
            return None
        return Imagined(actions, self.score(p, predicted), predicted)

    def score(self, p: Perception, predicted: dict[str, np.ndarray]) -> np.ndarray:
        """The satisfaction model's rating of each candidate's predicted perception, in the
        satisfaction's own units (``p``: the perception the candidates start from)."""
        sat = forward(self.models.get(self.satisfaction.id), self._satisfaction_inputs(predicted))[:, 0]
        return self.division.denormalize(self.satisfaction.target, np.clip(sat, -1, 1))

    def _satisfaction_inputs(self, predicted: dict[str, np.ndarray], clamp: bool = True) -> np.ndarray:
        """The satisfaction model's inputs for ``predicted``, within its support where
        ``clamp_satisfaction`` says (``clamp``: as the model is asked; not for novelty,
        which measures how far the imagined perception itself is from the samples)."""
        names = self.satisfaction.inputs
        x = np.stack([np.array([self.division.normalize(n, v) for v in predicted[n]]) for n in names],
                     axis=1).astype(np.float32)
        # As the model's samples were stored: under the motivation of its newest snapshot.
        x = self.division.satisfaction_input(x, self.motivation)
        support = satisfaction_support(self.models.slots[self.satisfaction.id].x, names,
                                       self.clamp_satisfaction if clamp else frozenset())
        return x if support is None else within_support(x, *support, np.zeros(len(names), bool))

    @property
    def motivation(self) -> str:
        """The motivation the satisfaction model's newest STM snapshot was taken under."""
        return self.models.slots[self.satisfaction.id].motivation if self.satisfaction else ""

    def world_novelty(self, p: Perception, actions: np.ndarray, other_actions: dict[str, float]) -> np.ndarray | None:
        """Per candidate: the distance (normalized units) from each world or internal
        model's input (the perception ``p`` and the candidate action) to the nearest sample
        of that model's STM, summed over the models that can run; None without samples."""
        now = {k: np.full(len(actions), v) for k, v in p.sensors.items()}
        total, any_stm = np.zeros(len(actions)), False
        for spec in self.dynamics:
            stm = self.models.slots[spec.id].x
            if not len(stm) or not all(p.visible.get(t, False) for t in spec.needs_visible_t):
                continue
            try:
                x = self._inputs(spec, now, actions, other_actions)
            except KeyError:
                continue
            if x.shape[1] != stm.shape[1]:
                continue
            total += _nearest(x, stm)
            any_stm = True
        return total if any_stm else None

    def novelty(self, imagined: Imagined) -> np.ndarray | None:
        """Per candidate: the distance (normalized units) from its imagined satisfaction-model
        input to the nearest sample of the satisfaction model's STM; None without samples."""
        stm = self.models.slots[self.satisfaction.id].x
        if not len(stm):
            return None
        x = self._satisfaction_inputs(imagined.predicted, clamp=False)
        return _nearest(x, stm)


def _nearest(x: np.ndarray, stm: np.ndarray) -> np.ndarray:
    """Per row of ``x``: the Euclidean distance to the nearest row of ``stm``."""
    return np.sqrt(((x[:, None, :] - stm[None, :, :]) ** 2).sum(-1)).min(1)
