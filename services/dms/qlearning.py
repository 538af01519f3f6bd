"""Object Q-learning with collateral effects (seed 001, Algorithm 3.1), exactly.

One Q table per interaction target (the seed's "users"; here the ball and the dock), all
values initialised to 1. When action ``a`` was executed with target ``i`` in state ``s``
and the robot reached ``s'`` with reward ``r``::

    collateral = sum over targets j != i of ( max_a Q_j(s'_j, a) - max_a Q_j(s_j, a) )
    V          = max_a Q_i(s'_i, a) + collateral
    Q_i(s_i, a) <- (1 - alpha) Q_i(s_i, a) + alpha (r + gamma V)

``s_j`` is the robot's state with respect to target j. Actions are chosen by Boltzmann
exploration with a temperature over every (target, action) pair; the learning rate starts
high and decays towards its minimum, after which learned values barely change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mdb.config import Config, check_range


class QConfig(Config):
    gamma: float = 0.9            # the seed's discount factor (delta)
    alpha_start: float = 0.9
    alpha_min: float = 0.05
    alpha_decay: float = 0.995    # alpha <- max(alpha_min, alpha * decay) per update
    temperature: float = 0.2      # Boltzmann temperature
    temperature_min: float = 0.02
    temperature_decay: float = 0.999
    initial_q: float = 1.0

    def __post_init__(self) -> None:
        check_range("gamma", self.gamma, 0.0, 1.0)
        check_range("alpha_start", self.alpha_start, 0.0, 1.0)
        check_range("alpha_min", self.alpha_min, 0.0, 1.0)
        check_range("temperature", self.temperature, 1e-6)


@dataclass
class ObjectQLearning:
    """Q tables ``q[target]`` of shape ``(n_states[target], n_actions[target])``."""

    config: QConfig
    n_states: dict[str, int]
    n_actions: dict[str, int]
    q: dict[str, np.ndarray] = field(default_factory=dict)
    alpha: float = 0.0
    temperature: float = 0.0
    updates: int = 0

    def __post_init__(self) -> None:
        for target in self.n_states:
            if target not in self.q:
                self.q[target] = np.full((self.n_states[target], self.n_actions[target]), self.config.initial_q)
        self.alpha = self.alpha or self.config.alpha_start
        self.temperature = self.temperature or self.config.temperature

    def update(self, target: str, action: int, state: dict[str, int], next_state: dict[str, int],
               reward: float) -> float:
        """Algorithm 3.1 for one executed (target, action); returns the new Q value."""
        if not math.isfinite(reward):
            raise ValueError(f"reward: must be finite, got {reward}")
        collateral = 0.0
        for other, table in self.q.items():
            if other == target:
                continue
            collateral += table[next_state[other]].max() - table[state[other]].max()
        value = self.q[target][next_state[target]].max() + collateral
        q = self.q[target][state[target], action]
        new_q = (1 - self.alpha) * q + self.alpha * (reward + self.config.gamma * value)
        self.q[target][state[target], action] = new_q
        self.updates += 1
        self.alpha = max(self.config.alpha_min, self.alpha * self.config.alpha_decay)
        self.temperature = max(self.config.temperature_min, self.temperature * self.config.temperature_decay)
        return float(new_q)

    def choose(self, state: dict[str, int], rng: np.random.Generator,
               allowed: dict[str, list[int]] | None = None) -> tuple[str, int]:
        """A (target, action) by Boltzmann exploration over every target's actions."""
        pairs, values = [], []
        for target, table in self.q.items():
            actions = range(table.shape[1]) if allowed is None else allowed.get(target, [])
            for a in actions:
                pairs.append((target, a))
                values.append(table[state[target], a])
        if not pairs:
            raise ValueError("choose: no action is allowed")
        v = np.array(values) / self.temperature
        p = np.exp(v - v.max())
        p /= p.sum()
        return pairs[int(rng.choice(len(pairs), p=p))]

    def greedy(self, state: dict[str, int]) -> tuple[str, int]:
        best = max(((t, a, table[state[t], a]) for t, table in self.q.items() for a in range(table.shape[1])),
                   key=lambda x: x[2])
        return best[0], best[1]
