"""Short-term memory: a bounded set of (inputs, target) samples with a replacement strategy.

Strategies, chosen by name:

- ``fifo``: the oldest sample leaves (the paper's AIBO experiment).
- ``saliency``: every sample (the stored ones and the candidate) gets a saliency score and
  the least salient leaves; if that is the candidate, it is not stored. With ``S`` the
  samples in the joint (inputs, target) space, for sample ``i``::

      distance_i   = mean_j ||s_i - s_j|| / max_k mean_j ||s_k - s_j||      (rarity, in [0, 1])
      complexity_i = |f(x_i) - y_i| / max_k |f(x_k) - y_k|                  (how badly the current
                                                                             model predicts it; 0
                                                                             without a model)
      relevance_i  = the initial relevance given when it was stored, in [0, 1]
      age_i        = min(1, (now - t_i) / capacity)                         (in iterations)

      saliency_i   = w_d * distance_i + w_c * complexity_i + w_r * relevance_i - w_t * age_i

  so a rare sample survives a flood of repetitive ones (they are close to each other,
  hence low distance), a badly predicted one is kept for the evolver to learn, and old
  ones slowly give way.
- ``coverage``: the new sample always goes in, in place of the stored sample nearest to it
  in the model's (normalized) input space. The STM stays spread over every input the robot
  has met, while each region holds its newest sample: a robot that now keeps the ball
  centred does not push out what it learned with the ball to one side (FIFO forgets it
  within ``capacity`` iterations), and a region whose targets changed is refreshed.

- ``spread``: the STM keeps the samples farthest apart (in the model's normalized input
  space). Of the two closest samples, the new one included, the one nearer to its next
  neighbour leaves (the older on a tie), so a new sample goes in only where it adds
  coverage, and the extremes stay. Under ``coverage`` a stream of samples creeping from
  the edge of what was seen towards its centre replaces the edge sample after sample;
  measured: a satisfaction STM under ``coverage`` had lost one side of the ball by
  iteration 60, and a tightly fitted model then peaked on the side it no longer saw.

Every change of content increments ``version``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mdb.config import Config, check_choice, check_range

STRATEGIES = ("fifo", "saliency", "coverage", "spread")
SPREAD_MAX_CAPACITY = 2000


class StmConfig(Config):
    capacity: int = 20
    strategy: str = "fifo"
    w_distance: float = 1.0
    w_complexity: float = 1.0
    w_relevance: float = 0.5
    w_age: float = 0.5
    # How the evolvers fit these samples (sent with every snapshot): 0 the MSE, > 0 the
    # Huber loss with this delta in normalized units.
    huber_delta: float = 0.0
    # Hold one context's samples only: a sample taken under another motivation than the
    # stored ones empties the STM first, so the satisfaction model (and the LTM's models
    # of that motivation, which the evolvers are seeded with) are judged on the new
    # motivation's samples alone, not on a mix that any constant fits.
    per_context: bool = False
    # With per_context: a motivation met before starts from the samples its STM held when
    # the robot left it, not empty. A satisfaction STM that starts empty is judged on one,
    # two, three samples after the return, which any network fits; the evolvers then
    # prefer a model fitted to those few over the LTM's model of the motivation
    # (bench/ltm_recovery.py: errors of 0.4-7.8 on the play samples in the first
    # iterations back, against 0.0007 for the LTM's newest play model).
    resume_context: bool = False

    def __post_init__(self) -> None:
        check_range("capacity", self.capacity, 1, 100_000)
        if self.resume_context and not self.per_context:
            raise ValueError("resume_context: needs per_context = true (an STM that holds one motivation)")
        check_range("huber_delta", self.huber_delta, 0.0, 2.0)
        check_choice("strategy", self.strategy, STRATEGIES)
        if self.strategy == "spread" and self.capacity > SPREAD_MAX_CAPACITY:
            # Every new sample is compared with every pair of stored ones.
            raise ValueError(f"capacity: a spread STM holds at most {SPREAD_MAX_CAPACITY} samples, "
                             f"got {self.capacity}")


Predictor = Callable[[np.ndarray], np.ndarray]


@dataclass
class Snapshot:
    version: int
    inputs: np.ndarray   # (n, n_inputs) float32
    targets: np.ndarray  # (n, n_outputs) float32


class Stm:
    def __init__(self, config: StmConfig, n_inputs: int, n_outputs: int = 1) -> None:
        self.config = config
        self.n_inputs, self.n_outputs = n_inputs, n_outputs
        cap = config.capacity
        self._x = np.zeros((cap, n_inputs), np.float32)
        self._y = np.zeros((cap, n_outputs), np.float32)
        self._time = np.zeros(cap, np.int64)
        self._relevance = np.zeros(cap, np.float32)
        # Pairwise distances between stored samples, kept up to date one row at a time, so
        # that a saliency decision costs O(capacity), not O(capacity^2).
        self._dist = np.zeros((cap, cap), np.float64) if config.strategy == "saliency" else None
        self.size = 0
        self.version = 0
        self._next = 0          # FIFO ring position
        self.predictor: Predictor | None = None
        self.context = ""       # the motivation the newest stored sample was taken under
        self._banks: dict[str, dict] = {}   # resume_context: each left motivation's samples

    def add(self, x: np.ndarray, y: float | np.ndarray, t: int, relevance: float = 1.0, context: str = "") -> bool:
        """Offer a sample seen at iteration ``t`` (``y``: one target per output); return
        whether the content changed (a new version to announce): the sample was stored, or
        a per-context STM switched to another motivation's samples."""
        x = np.asarray(x, np.float32).reshape(-1)
        y = np.asarray(y, np.float32).reshape(-1)
        if x.shape[0] != self.n_inputs:
            raise ValueError(f"inputs: {x.shape[0]} values, this STM holds {self.n_inputs}")
        if y.shape[0] != self.n_outputs:
            raise ValueError(f"targets: {y.shape[0]} values, this STM holds {self.n_outputs}")
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            raise ValueError("sample: contains NaN or infinity")
        if self.config.per_context and self.size and context != self.context:
            self._switch_context(context)
            self.context = context
            if not self._store(x, y, t, relevance):
                self.version += 1   # the sample was not kept, but the content changed
            return True
        if not self._store(x, y, t, relevance):
            return False
        self.context = context
        return True

    def _store(self, x: np.ndarray, y: np.ndarray, t: int, relevance: float) -> bool:
        """Put the sample in by the strategy; True when it was kept (a new version)."""
        if self.size < self.config.capacity:
            slot = self.size
            self.size += 1
        elif self.config.strategy == "fifo":
            slot = self._next
            self._next = (self._next + 1) % self.config.capacity
        elif self.config.strategy == "coverage":
            slot = int(np.argmin(((self._x - x) ** 2).sum(1)))
        elif self.config.strategy == "spread":
            slot = self._least_spread(x)
            if slot is None:
                return False
        else:
            slot = self._least_salient(x, y, t, float(relevance))
            if slot is None:
                return False
        self._x[slot], self._y[slot] = x, y
        self._time[slot], self._relevance[slot] = t, np.clip(relevance, 0.0, 1.0)
        if self._dist is not None:
            self._update_distances(slot)
        self.version += 1
        return True

    def _switch_context(self, context: str) -> None:
        """Another motivation: start over, or (resume_context) from what it held when left."""
        if self.config.resume_context:
            self._banks[self.context] = self._content()
        bank = self._banks.pop(context, None) if self.config.resume_context else None
        if bank is None:
            self.size, self._next = 0, 0
        else:
            self._load_content(bank)

    def _content(self) -> dict:
        n = self.size
        return {"size": n, "next": self._next, "x": self._x[:n].tobytes(), "y": self._y[:n].tobytes(),
                "time": self._time[:n].tobytes(), "relevance": self._relevance[:n].tobytes()}

    def _load_content(self, c: dict) -> None:
        n = min(int(c["size"]), self.config.capacity)
        self._x[:n] = np.frombuffer(c["x"], np.float32).reshape(-1, self.n_inputs)[:n]
        self._y[:n] = np.frombuffer(c["y"], np.float32).reshape(-1, self.n_outputs)[:n]
        self._time[:n] = np.frombuffer(c["time"], np.int64)[:n]
        self._relevance[:n] = np.frombuffer(c["relevance"], np.float32)[:n]
        self.size = n
        self._next = int(c["next"]) % self.config.capacity
        if self._dist is not None:
            for slot in range(n):
                self._update_distances(slot)

    def _least_spread(self, x: np.ndarray) -> int | None:
        """The stored slot to overwrite with ``x``, or None when ``x`` itself adds least.

        Removing one of the closest pair is what keeps the smallest distance between the
        samples largest (greedy k-centre); of the two, the one whose next neighbour is
        nearer is the more redundant."""
        points = np.concatenate([self._x, x[None, :]]).astype(np.float64)
        d = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
        np.fill_diagonal(d, np.inf)
        i, j = (int(k) for k in np.unravel_index(int(np.argmin(d)), d.shape))
        d[i, j] = d[j, i] = np.inf
        second_i, second_j = d[i].min(), d[j].min()
        new = len(self._x)
        if second_i == second_j:
            # The older leaves; the new sample is the newest of all.
            drop = min((i, j), key=lambda k: (np.inf if k == new else self._time[k], k))
        else:
            drop = i if second_i < second_j else j
        return None if drop == new else drop

    def _joint(self, n: int) -> np.ndarray:
        return np.concatenate([self._x[:n], self._y[:n]], axis=1).astype(np.float64)

    def _distances_to(self, x: np.ndarray, y: np.ndarray, n: int) -> np.ndarray:
        joint = self._joint(n)
        point = np.concatenate([x, y]).astype(np.float64)
        return np.sqrt(((joint - point) ** 2).sum(1))

    def _update_distances(self, slot: int) -> None:
        n = self.size
        row = self._distances_to(self._x[slot], self._y[slot], n)
        row[slot] = 0.0
        self._dist[slot, :n] = row
        self._dist[:n, slot] = row

    def saliency(self, x: np.ndarray, y: np.ndarray, times: np.ndarray, relevance: np.ndarray,
                 now: int, mean_d: np.ndarray) -> np.ndarray:
        """Saliency of samples ``(x, y)`` with mean distances ``mean_d`` (the module doc's formula)."""
        c = self.config
        distance = mean_d / mean_d.max() if mean_d.max() > 0 else np.zeros_like(mean_d)
        complexity = np.zeros(len(mean_d))
        if self.predictor is not None and c.w_complexity:
            pred = np.asarray(self.predictor(x), np.float64).reshape(len(x), -1)
            err = np.abs(pred - y.reshape(len(x), -1)).mean(1)
            err = np.where(np.isfinite(err), err, 0.0)
            complexity = err / err.max() if err.max() > 0 else complexity
        age = np.minimum(1.0, (now - times) / c.capacity)
        return c.w_distance * distance + c.w_complexity * complexity + c.w_relevance * relevance - c.w_age * age

    def _least_salient(self, x: np.ndarray, y: np.ndarray, t: int, relevance: float) -> int | None:
        n = self.size
        xs = np.concatenate([self._x[:n], x[None, :]])
        ys = np.concatenate([self._y[:n], y[None, :]]).astype(np.float32)
        times = np.concatenate([self._time[:n], [t]])
        rel = np.concatenate([self._relevance[:n], [relevance]])
        to_candidate = self._distances_to(x, y, n)
        sums = np.concatenate([self._dist[:n, :n].sum(1) + to_candidate, [to_candidate.sum()]])
        score = self.saliency(xs, ys, times, rel, t, sums / n)
        worst = int(np.argmin(score))
        return None if worst == n else worst

    def snapshot(self) -> Snapshot:
        """Samples in insertion order for FIFO, in slot order otherwise."""
        n = self.size
        if self.config.strategy == "fifo" and n == self.config.capacity:
            order = np.r_[self._next:n, 0:self._next]
        else:
            order = np.arange(n)
        return Snapshot(self.version, self._x[order].copy(), self._y[order].copy())

    def times(self) -> np.ndarray:
        return self._time[:self.size].copy()

    # --- persistence -------------------------------------------------------------------

    def state(self) -> dict:
        return {"version": self.version, "context": self.context, **self._content(),
                "banks": {c: dict(b) for c, b in self._banks.items()}}

    def restore(self, state: dict) -> None:
        self._load_content(state)
        self.version = int(state["version"])
        self.context = str(state.get("context", ""))
        # Journals written before resume_context have no banks; an STM that does not resume
        # ignores them.
        banks = state.get("banks", {}) if self.config.resume_context else {}
        for c, b in banks.items():
            np.frombuffer(b["x"], np.float32).reshape(-1, self.n_inputs)   # the same shape, or ValueError
        self._banks = {str(c): dict(b) for c, b in banks.items()}
