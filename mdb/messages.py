"""Message schemas of the bus contract, MessagePack on the wire.

Every message is a ``msgspec.Struct`` decoded with its own type, so a wrong type or a
missing field is reported with the field's path. Checks that types cannot express (finite
numbers, matching sizes) live in ``__post_init__`` and name the field. Schemas evolve
compatibly: a new field always gets a default, and unknown fields from newer senders are
ignored by older receivers.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import msgspec
import numpy as np

from mdb.genome import Genome
from mdb.robot_config import previous_action

DEFAULT_MAX_PAYLOAD = 4 * 1024 * 1024

T = TypeVar("T", bound="Message")


class MessageError(ValueError):
    """A payload that was rejected at the boundary; ``str()`` says what was wrong."""


class Message(msgspec.Struct, kw_only=True):
    """Base of every bus message."""


def _finite(field: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{field}: must be finite, got {value}")


def _finite_map(field: str, values: dict[str, float]) -> None:
    for name, value in values.items():
        if not math.isfinite(value):
            raise ValueError(f"{field}[{name!r}]: must be finite, got {value}")


def _non_negative(field: str, value: int) -> None:
    if value < 0:
        raise ValueError(f"{field}: must be >= 0, got {value}")


class Matrix(msgspec.Struct, kw_only=True, frozen=True):
    """A float32 matrix: ``rows x cols`` little-endian values, row-major."""

    rows: int
    cols: int
    data: bytes

    def __post_init__(self) -> None:
        _non_negative("rows", self.rows)
        _non_negative("cols", self.cols)
        if len(self.data) != self.rows * self.cols * 4:
            raise ValueError(
                f"data: {len(self.data)} bytes for a {self.rows}x{self.cols} float32 matrix, "
                f"expected {self.rows * self.cols * 4}"
            )
        if not np.isfinite(self.array()).all():
            raise ValueError("data: contains NaN or infinity")

    @classmethod
    def of(cls, array: np.ndarray) -> "Matrix":
        a = np.ascontiguousarray(array, dtype="<f4")
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2:
            raise ValueError(f"Matrix.of needs a 1-D or 2-D array, got shape {a.shape}")
        return cls(rows=a.shape[0], cols=a.shape[1], data=a.tobytes())

    def array(self) -> np.ndarray:
        return np.frombuffer(self.data, dtype="<f4").reshape(self.rows, self.cols)


# --- robot side -------------------------------------------------------------------------


class Perception(Message):
    """What the gateway's perception package made of one sensor frame."""

    seq: int
    stamp: float
    sensors: dict[str, float]
    visible: dict[str, bool] = {}

    def __post_init__(self) -> None:
        _non_negative("seq", self.seq)
        _finite("stamp", self.stamp)
        _finite_map("sensors", self.sensors)


class Action(Message):
    """The action the gateway actually applied for ``seq``, and where it came from."""

    seq: int
    stamp: float
    actuators: dict[str, float]
    # command | hold | stop | behavior: which part of the reactive executor decided.
    source: str = "command"

    def __post_init__(self) -> None:
        _non_negative("seq", self.seq)
        _finite("stamp", self.stamp)
        _finite_map("actuators", self.actuators)


class Command(Message):
    """The behaviour service's chosen action for perception ``seq``."""

    seq: int
    actuators: dict[str, float]
    stamp: float = 0.0
    by: str = ""
    # A go-ahead (no actuators, lockstep with a shipped controller driving): the version of
    # the controller it goes ahead with; the gateway acts once that version is installed
    # (0: whatever is installed). Commands and controllers travel on different keys, and
    # nothing orders deliveries across keys.
    behavior_version: int = 0

    def __post_init__(self) -> None:
        _non_negative("seq", self.seq)
        _finite("stamp", self.stamp)
        _finite_map("actuators", self.actuators)
        _non_negative("behavior_version", self.behavior_version)


class BehaviorCurrent(Message):
    """An ANN controller (perception -> action) for the gateway's reactive executor."""

    genome: Genome
    inputs: list[str]
    outputs: list[str]
    fitness: float
    version: int = 0
    # model id -> STM version the controller was evaluated on (coherence).
    models: dict[str, int] = {}
    # True: the controller drives the robot (the behaviour's `selection = "evolved"`): the
    # gateway acts with it at once instead of waiting for a command first.
    drives: bool = False

    def __post_init__(self) -> None:
        _finite("fitness", self.fitness)
        if len(self.inputs) != self.genome.n_inputs:
            raise ValueError(
                f"inputs: {len(self.inputs)} names for a network with {self.genome.n_inputs} inputs")
        if len(self.outputs) != self.genome.n_outputs:
            raise ValueError(
                f"outputs: {len(self.outputs)} names for a network with {self.genome.n_outputs} outputs")


# --- motivation -------------------------------------------------------------------------


class Satisfaction(Message):
    """Satisfaction of iteration ``seq`` under the active motivation."""

    seq: int
    value: float
    motivation: str

    def __post_init__(self) -> None:
        _non_negative("seq", self.seq)
        _finite("value", self.value)


class Motivation(Message):
    """The DMS's state: dominant motivation, active skill, drives, wellbeing, Q values."""

    stamp: float
    motivation: str
    skill: str
    drives: dict[str, float]
    wellbeing: float
    seq: int = 0
    skill_state: str = "activated"
    # target ("ball", "dock") -> skill -> Q value in the current state.
    q_values: dict[str, dict[str, float]] = {}
    # The actuators the active skill holds on iteration seq (resting: standing still), which
    # the behaviour commands instead of what it imagines when it follows skills; {}: none.
    actuators: dict[str, float] = {}

    def __post_init__(self) -> None:
        _finite("stamp", self.stamp)
        _finite("wellbeing", self.wellbeing)
        _finite_map("drives", self.drives)
        _finite_map("actuators", self.actuators)
        for target, row in self.q_values.items():
            _finite_map(f"q_values[{target!r}]", row)


# --- memory -----------------------------------------------------------------------------


class StmVersion(Message):
    """A new content of one model's STM is available."""

    model: str
    version: int
    size: int
    # The motivation the newest sample was taken under (the STM's context).
    motivation: str = ""

    def __post_init__(self) -> None:
        _non_negative("version", self.version)
        _non_negative("size", self.size)


class StmIngested(Message):
    """The memory has taken in iteration ``seq``: the pair that ends at it, with its
    satisfaction. ``versions`` are the STM versions that include it (the lockstep barrier
    waits for every model's evolution on these)."""

    seq: int
    versions: dict[str, int]
    sizes: dict[str, int] = {}
    motivation: str = ""

    def __post_init__(self) -> None:
        _non_negative("seq", self.seq)
        for name, v in self.versions.items():
            _non_negative(f"versions[{name!r}]", v)


class StmSnapshot(Message):
    """One model's STM: normalized inputs and targets, one row per sample."""

    model: str
    version: int
    inputs: Matrix
    targets: Matrix
    input_names: list[str] = []
    target_names: list[str] = []
    # Optional per-sample weights for the fitness (e.g. saliency); one column.
    weights: Matrix | None = None
    motivation: str = ""
    # The fitness to fit these samples with: 0 the MSE, > 0 the Huber loss with this delta
    # (normalized units); the evolvers minimize it and the behaviour judges models by it.
    huber_delta: float = 0.0

    def __post_init__(self) -> None:
        _non_negative("version", self.version)
        if not (math.isfinite(self.huber_delta) and self.huber_delta >= 0):
            raise ValueError(f"huber_delta: must be a finite number >= 0, got {self.huber_delta}")
        if self.inputs.rows != self.targets.rows:
            raise ValueError(
                f"targets: {self.targets.rows} rows but inputs has {self.inputs.rows}")
        if self.input_names and len(self.input_names) != self.inputs.cols:
            raise ValueError(
                f"input_names: {len(self.input_names)} names for {self.inputs.cols} input columns")
        if self.target_names and len(self.target_names) != self.targets.cols:
            raise ValueError(
                f"target_names: {len(self.target_names)} names for {self.targets.cols} target columns")
        if self.weights is not None and (self.weights.rows, self.weights.cols) != (self.inputs.rows, 1):
            raise ValueError(
                f"weights: shape {self.weights.rows}x{self.weights.cols}, expected {self.inputs.rows}x1")


class LtmEntry(Message):
    """A model kept in long-term memory with the context it was learned in."""

    model: str
    genome: Genome
    fitness: float
    motivation: str = ""
    fitness_history: list[float] = []
    stm_summary: dict[str, float] = {}
    stamp: float = 0.0
    entry_id: int = 0

    def __post_init__(self) -> None:
        _finite("fitness", self.fitness)
        for i, f in enumerate(self.fitness_history):
            _finite(f"fitness_history[{i}]", f)
        _finite_map("stm_summary", self.stm_summary)


class LtmReply(Message):
    model: str
    entries: list[LtmEntry]


# --- evolvers ---------------------------------------------------------------------------


class ModelBest(Message):
    """An island's best model, with the STM version it was scored on."""

    model: str
    worker: str
    genome: Genome
    fitness: float
    stm_version: int
    generation: int
    stamp: float = 0.0

    def __post_init__(self) -> None:
        _finite("fitness", self.fitness)
        _non_negative("stm_version", self.stm_version)
        _non_negative("generation", self.generation)


class Migrants(Message):
    """Individuals an island sends to its siblings every few generations (in a lockstep run:
    once per version it finishes, possibly none, see :mod:`services.evolver.exchange`)."""

    model: str
    worker: str
    generation: int
    genomes: list[Genome]
    fitness: list[float]
    stm_version: int = -1        # the version (or context round) they were evolved on

    def __post_init__(self) -> None:
        if len(self.fitness) != len(self.genomes):
            raise ValueError(f"fitness: {len(self.fitness)} values for {len(self.genomes)} genomes")
        for i, f in enumerate(self.fitness):
            if math.isnan(f):
                raise ValueError(f"fitness[{i}]: NaN")


class ContextModel(msgspec.Struct, kw_only=True, frozen=True):
    """One current model of a :class:`BehaviorContext`, with the names of what it reads
    and predicts."""

    model: str
    genome: Genome
    inputs: list[str]
    outputs: list[str]
    stm_version: int = 0
    # Per input, its range in the model's newest STM snapshot (normalized): a controller is
    # imagined with the model's sensor inputs clamped to it (the behaviour's
    # ``clamp_to_support``). Empty: the model is asked as it is.
    low: list[float] = []
    high: list[float] = []
    # The outputs it predicts as their change over a step ([division] predict_change),
    # each also one of its inputs.
    predicts_change: list[str] = []
    # The inputs it reads as their magnitude (the satisfaction model's [division]
    # satisfaction_even), each one of its inputs.
    magnitude: list[str] = []


def _check_support(where: str, m: ContextModel) -> None:
    if not (m.low or m.high):
        return
    for name, bound in (("low", m.low), ("high", m.high)):
        if len(bound) != len(m.inputs):
            raise ValueError(f"{where} ({m.model}).{name}: {len(bound)} values for {len(m.inputs)} inputs")
        for i, v in enumerate(bound):
            _finite(f"{where} ({m.model}).{name}[{i}]", v)
    for i, (lo, hi) in enumerate(zip(m.low, m.high)):
        if lo > hi:
            raise ValueError(f"{where} ({m.model}).low[{i}]: {lo} is above high[{i}] ({hi})")


class BehaviorContext(Message):
    """What controller islands evolve behaviours in: the behaviour service's current world,
    internal and satisfaction models, and imagined start states from the STM (normalized,
    one column per controller input). ``round`` numbers the contexts; an island's best
    (``ModelBest`` of the behaviour id) carries the round it was scored on as its
    ``stm_version``."""

    behavior: str
    round: int
    actuator: str
    inputs: list[str]
    dynamics: list[ContextModel]
    satisfaction: ContextModel
    starts: Matrix
    horizon: int = 5
    motivation: str = ""

    def __post_init__(self) -> None:
        _non_negative("round", self.round)
        if not 1 <= self.horizon <= 1000:
            raise ValueError(f"horizon: must be in 1..1000, got {self.horizon}")
        if not self.inputs:
            raise ValueError("inputs: a controller needs at least one input")
        if len(set(self.inputs)) != len(self.inputs):
            raise ValueError(f"inputs: names repeat in {self.inputs}")
        if self.starts.cols != len(self.inputs) or self.starts.rows == 0:
            raise ValueError(f"starts: {self.starts.rows}x{self.starts.cols}, expected at least one row of "
                             f"{len(self.inputs)} columns (one per input)")
        for where, m in [*((f"dynamics[{i}]", m) for i, m in enumerate(self.dynamics)),
                         ("satisfaction", self.satisfaction)]:
            if (m.genome.n_inputs, m.genome.n_outputs) != (len(m.inputs), len(m.outputs)):
                raise ValueError(f"{where} ({m.model}): network {m.genome.layers} for {len(m.inputs)} inputs -> "
                                 f"{len(m.outputs)} outputs")
            _check_support(where, m)
            wrong = set(m.predicts_change) - (set(m.outputs) & set(m.inputs))
            if wrong:
                raise ValueError(f"{where} ({m.model}).predicts_change: {sorted(wrong)} are not outputs it also reads")
            if not set(m.magnitude) <= set(m.inputs):
                raise ValueError(f"{where} ({m.model}).magnitude: {sorted(set(m.magnitude) - set(m.inputs))} "
                                 "are not inputs it reads")
            readable = set(self.inputs) | ({self.actuator, previous_action(self.actuator)}
                                           if where != "satisfaction" else set())
            if not set(m.inputs) <= readable:
                raise ValueError(f"{where} ({m.model}): reads {sorted(set(m.inputs) - readable)}, neither "
                                 "inputs nor the actuator (or its previous value)")
            if where != "satisfaction" and not set(m.outputs) <= set(self.inputs):
                raise ValueError(f"{where} ({m.model}): predicts {sorted(set(m.outputs) - set(self.inputs))}, "
                                 "which are not inputs")
        if len(self.satisfaction.outputs) != 1:
            raise ValueError(f"satisfaction ({self.satisfaction.model}): {len(self.satisfaction.outputs)} outputs, "
                             "expected 1")


# --- runtime ----------------------------------------------------------------------------


class Status(Message):
    """Reply of every service's status queryable."""

    service: str
    instance: str
    robot: str
    host: str
    pid: int
    started: float
    uptime_s: float
    counters: dict[str, int] = {}
    rates: dict[str, float] = {}
    rejected: dict[str, int] = {}
    last_error: str = ""
    extra: dict[str, Any] = {}


class ErrorReply(Message):
    """Payload of a queryable's error reply."""

    error: str


# --- codec ------------------------------------------------------------------------------

_encoder = msgspec.msgpack.Encoder()
_decoders: dict[type, msgspec.msgpack.Decoder] = {}


def encode(message: msgspec.Struct) -> bytes:
    return _encoder.encode(message)


def decode(schema: type[T], payload: bytes | bytearray | memoryview,
           max_bytes: int = DEFAULT_MAX_PAYLOAD) -> T:
    """Decode and validate ``payload`` as ``schema``; raise ``MessageError`` saying why not."""
    name = schema.__name__
    if len(payload) > max_bytes:
        raise MessageError(f"{name}: payload of {len(payload)} bytes exceeds the limit of {max_bytes}")
    decoder = _decoders.get(schema)
    if decoder is None:
        decoder = _decoders[schema] = msgspec.msgpack.Decoder(schema)
    try:
        return decoder.decode(payload)
    except msgspec.ValidationError as exc:
        raise MessageError(f"{name}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MessageError(f"{name}: malformed MessagePack ({exc})") from None
