"""ANN controllers imagined inside the current models (pure logic, no bus).

A controller reads the normalized sensors of its inputs and gives a normalized action in
[-1, 1]. Its worth is the mean satisfaction the models predict over ``horizon`` imagined
steps from start states taken from the STM: at each step the controller acts, the world
and internal models whose outputs are among its inputs predict the next state, and the
satisfaction model scores it (a model that predicts a sensor's change has it added to the
state). A model that reads the action of the iteration before
(``previous_<actuator>``) gets the controller's action of the step before. The behaviour service builds the :class:`ImaginedWorld` from
the models it holds current and sends it to the controller islands (evolvers of a
behaviour id), which evolve controllers on it; the behaviour re-scores what they send on
the models current when it arrives, so both judge by this one function.

With the behaviour's ``clamp_to_support`` each world or internal model carries the range
its inputs span in its newest STM snapshot, and its sensor inputs are clamped to it at every
imagined step (not the actuator), as in the behaviour's direct decisions
(:mod:`services.behavior.imagination`): a controller is not rated on what a model says
beyond its samples. With ``clamp_satisfaction`` the satisfaction model carries a range too,
for the inputs named there (the others span [-1, 1]), and is asked within it. The inputs of
``[division] satisfaction_even`` reach the satisfaction model as their magnitude, as in its
samples.

The exported genome takes raw sensor values and gives the actuator's value in its own
units (the normalization is folded into the first and last layers), so the gateway's
reactive executor runs it as is.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mdb.genome import ACTIVATIONS, Genome, forward, unpack
from mdb.messages import BehaviorContext
from mdb.robot_config import previous_action


def within_support(x: np.ndarray, low: np.ndarray, high: np.ndarray, free: np.ndarray) -> np.ndarray:
    """``x`` (..., one column per model input) with each input that is not ``free`` (the
    actions) clamped to ``[low, high]``: a model asked only within the range it was fitted on."""
    return np.clip(x, np.where(free, -np.inf, low), np.where(free, np.inf, high)).astype(np.float32)


def satisfaction_support(x: np.ndarray, inputs: tuple[str, ...] | list[str],
                         clamped: frozenset[str] | set[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """The range a satisfaction model is asked within: per input named in ``clamped``, the
    range it spans in the model's STM snapshot ``x`` (normalized, one column per input);
    the whole normalized range [-1, 1] for the others (no clamp: normalized values lie
    there). None without a snapshot, or with nothing clamped."""
    if not clamped or not len(x) or x.shape[1] != len(inputs):
        return None
    mask = np.array([n in clamped for n in inputs])
    low = np.where(mask, x.min(0), -1.0).astype(np.float32)
    high = np.where(mask, x.max(0), 1.0).astype(np.float32)
    return low, high


def advance(now: np.ndarray | float, y: np.ndarray, predicts_change: bool) -> np.ndarray:
    """A model's output ``y`` (normalized, clipped) as the sensor's next normalized value:
    ``y`` itself, or, from a model of the change (``[division] predict_change``), ``now`` + ``y``."""
    return np.clip(now + y, -1, 1) if predicts_change else y


@dataclass(frozen=True)
class ImaginedModel:
    genome: Genome
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    # (low, high) per input: its range in the model's newest STM snapshot, to clamp the
    # sensor inputs to; None: asked as it is.
    support: tuple[np.ndarray, np.ndarray] | None = None
    # The outputs it predicts as their change over a step (added to the imagined state).
    predicts_change: tuple[str, ...] = ()
    # The inputs it reads as their magnitude ([division] satisfaction_even).
    magnitude: tuple[str, ...] = ()

    @cached_property
    def _folded(self) -> np.ndarray:
        """Per input, whether it is one of ``magnitude`` (once per model, not per imagined step)."""
        return np.array([n in self.magnitude for n in self.inputs])

    def read(self, x: np.ndarray) -> np.ndarray:
        """``x`` (..., one column per input) as a model without actuator inputs (the
        satisfaction model) reads it: the ``magnitude`` inputs as their absolute value, then
        every input clamped to its support."""
        if self.magnitude:
            x = np.where(self._folded, np.abs(x), x).astype(np.float32)
        return x if self.support is None else within_support(x, *self.support, np.zeros(len(self.inputs), bool))


@dataclass(frozen=True)
class ImaginedWorld:
    """The models a controller is imagined in. ``inputs`` are the controller's inputs and
    the imagined state; each dynamics model reads state variables and the ``actuator``
    and predicts some of the state; the satisfaction model reads state variables."""

    inputs: tuple[str, ...]
    actuator: str
    dynamics: tuple[ImaginedModel, ...]
    satisfaction: ImaginedModel

    @classmethod
    def of(cls, context: BehaviorContext) -> "ImaginedWorld":
        """The world of a context (which validated its shapes and names on decoding)."""
        def model(m) -> ImaginedModel:
            support = (np.array(m.low, np.float32), np.array(m.high, np.float32)) if m.low else None
            return ImaginedModel(m.genome, tuple(m.inputs), tuple(m.outputs), support, tuple(m.predicts_change),
                                 tuple(m.magnitude))

        return cls(tuple(context.inputs), context.actuator, tuple(model(m) for m in context.dynamics),
                   model(context.satisfaction))


def _batched_forward(layers: list[int], population: np.ndarray, x: np.ndarray,
                     activation: str = "tanh", output_activation: str = "linear") -> np.ndarray:
    """Outputs of P networks (one weight vector per row of ``population``) for their own
    inputs ``x`` of shape (P, S, n_in): one batched matmul per layer."""
    p = len(population)
    h, pos = x, 0
    hidden, output = ACTIVATIONS[activation], ACTIVATIONS[output_activation]
    for i, (a, b) in enumerate(zip(layers[:-1], layers[1:])):
        w = population[:, pos:pos + a * b].reshape(p, a, b)
        pos += a * b
        bias = population[:, pos:pos + b].reshape(p, 1, b)
        pos += b
        h = np.matmul(h, w) + bias
        h = output(h) if i == len(layers) - 2 else hidden(h)
    return h


def rollout(world: ImaginedWorld, layers: list[int], population: np.ndarray, starts: np.ndarray,
            horizon: int) -> np.ndarray:
    """Mean predicted satisfaction (normalized) of each controller (row of ``population``,
    weights of ``layers``) over ``horizon`` imagined steps from each start state."""
    population = np.asarray(population, np.float32)
    p, s = len(population), len(starts)
    index = {n: i for i, n in enumerate(world.inputs)}
    z = np.broadcast_to(np.asarray(starts, np.float32), (p, s, len(world.inputs))).copy()   # (P, S, n_in)
    total = np.zeros((p, s))
    sat = world.satisfaction
    free = [np.array([n == world.actuator for n in m.inputs]) for m in world.dynamics]   # the actuator
    before = previous_action(world.actuator)
    previous = None
    with np.errstate(all="ignore"):
        for _ in range(horizon):
            actions = np.clip(_batched_forward(layers, population, z)[..., 0], -1, 1)   # (P, S)
            # A model reading the action of the iteration before sees, at the first step,
            # the controller's own action: a controller drives the robot all along.
            previous = actions if previous is None else previous
            nxt = z.copy()
            for m, actuator in zip(world.dynamics, free):
                x = np.stack([actions if n == world.actuator else previous if n == before else z[..., index[n]]
                              for n in m.inputs], -1)
                if m.support is not None:
                    x = within_support(x, *m.support, actuator)
                y = np.clip(forward(m.genome, x), -1, 1)
                for j, name in enumerate(m.outputs):
                    nxt[..., index[name]] = advance(z[..., index[name]], y[..., j], name in m.predicts_change)
            z, previous = nxt, actions
            total += forward(sat.genome, sat.read(np.stack([z[..., index[n]] for n in sat.inputs], -1)))[..., 0]
    value = (total / horizon).mean(1)
    return np.where(np.isfinite(value), value, -np.inf)


def export(genome: Genome, inputs: list[str], actuator: str,
           ranges: dict[str, tuple[float, float]]) -> Genome:
    """The same controller on raw sensors, giving the actuator's real value: the inputs'
    normalization folded into the first layer, the actuator's range into the last."""
    params = [(w.astype(np.float64), b.astype(np.float64)) for w, b in unpack(genome.layers, genome.vector())]
    lo = np.array([ranges[n][0] for n in inputs])
    hi = np.array([ranges[n][1] for n in inputs])
    a, c = 2.0 / (hi - lo), -2.0 * lo / (hi - lo) - 1.0      # x_n = a x + c
    w, b = params[0]
    params[0] = (a[:, None] * w, b + c @ w)
    alo, ahi = ranges[actuator]
    scale, mid = (ahi - alo) / 2, (ahi + alo) / 2
    w, b = params[-1]
    params[-1] = (w * scale, b * scale + mid)
    vec = np.concatenate([x for w, b in params for x in (w.ravel(), b)]).astype(np.float32)
    return Genome.from_vector(genome.layers, vec, genome.activation, genome.output_activation)


class ImaginedRollouts:
    """The fitness of a controller island (what a model island's ``BatchedMLP`` is to its
    STM): minus the rollout's mean satisfaction, on the world and start states of the
    newest context (the engine minimizes)."""

    def __init__(self, layers: list[int], activation: str = "tanh", output_activation: str = "linear") -> None:
        if (activation, output_activation) != ("tanh", "linear") or len(layers) < 2:
            raise ValueError(f"controllers: a tanh network with a linear output, got {activation}/{output_activation}")
        self.layers = list(layers)
        self.world: ImaginedWorld | None = None
        self.starts = np.zeros((0, layers[0]), np.float32)
        self.horizon = 1

    def set_world(self, world: ImaginedWorld, starts: np.ndarray, horizon: int) -> None:
        self.world, self.starts, self.horizon = world, np.asarray(starts, np.float32), horizon

    @property
    def n_samples(self) -> int:
        return len(self.starts) if self.world is not None else 0

    def fitness(self, population: np.ndarray) -> np.ndarray:
        return -rollout(self.world, self.layers, population, self.starts, self.horizon)
