"""Object Q-learning with collateral effects (seed 001, Algorithm 3.1), exactly.

One Q table per interaction target (the seed's "users"; here the ball and the dock), all
values initialised to 1. When action ``a`` was executed with target ``i`` in state ``s``
and the robot reached ``s'`` with reward ``r``::

    collateral = sum over targets j != i of ( max_a Q_j(s'_j, a) - max_a Q_j(s_j, a) )
    V          = max_a Q_i(s'_i, a) + collateral
    Q_i(s_i, a) <- (1 - alpha) Q_i(s_i, a) + alpha (r + gamma V)

``s_j`` is the robot's state with respect to target j. Actions are chosen by Boltzmann
exploration with a temperature over the skills (each at its best target's value) or over
every (target, action) pair. The learning rate follows
seed 001: it stays at its highest for an exploration phase (``alpha_hold_updates``), then
decays to its minimum, where the exploitation phase starts and (``exploit_at_min``) the Q
values do not change anymore (or, ``exploitation_learns``, go on learning at the minimum
while the draw exploits them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mdb.config import Config, check_choice, check_range

BOLTZMANN_OVER = ("pairs", "skills")
UNTRIED = ("initial", "tried_mean")


class QConfig(Config):
    gamma: float = 0.9            # the seed's discount factor (delta)
    alpha_start: float = 0.9
    alpha_min: float = 0.05
    alpha_hold_updates: int = 100  # updates at alpha_start before the decay begins
    alpha_decay: float = 0.99     # then alpha <- max(alpha_min, alpha * decay) per update
    exploit_at_min: bool = True   # at alpha_min the Q values stop changing (seed 001)
    temperature: float = 0.2      # Boltzmann temperature
    temperature_min: float = 0.02
    temperature_decay: float = 0.999
    # False: Boltzmann over the Q values divided by the temperature, which then is in the
    # rewards' units. True: over the Q values divided by the temperature times their spread
    # in the state (best minus worst candidate), so that the temperature says how much more
    # often the best skill is drawn than the worst (exp(1 / temperature) times) whatever the
    # scale of the rewards; equal values are drawn alike.
    temperature_relative: bool = False
    # Once the exploitation phase has begun (``exploit_at_min``: alpha at its minimum), the
    # skills are drawn at this temperature relative to the values' spread in the state (the
    # best exp(1 / temperature) times as often as the worst), so that what was learned is
    # used while nothing more is learned from exploring. 0: the exploration's draw goes on.
    exploitation_temperature: float = 0.0
    # False: in the exploitation phase the Q values are final (seed 001). True: the phase
    # still draws as ``exploitation_temperature`` says, but every run goes on updating its
    # value at alpha_min (with replay), so that a skill the near-greedy draw overvalued is
    # corrected by the runs it now gets: a value that fell short of converging when alpha
    # reached its minimum (a self-loop, chasing under energy, whose discounted cost takes
    # some 30 updates to add up) is not exploited for the rest of the robot's life.
    exploitation_learns: bool = False
    # ``exploitation_learns`` only: the count bonus of the exploitation phase's draw (the
    # exploration's is ``count_bonus``), so that near-greedy choice is optimistic about the
    # skills tried least (UCB-like) and tries each again while the values still learn.
    exploitation_count_bonus: float = 0.0
    # ``exploitation_learns`` only: the exploitation phase's draw begins in a state once every
    # skill available there has had this many updates in it; until then the draw there is
    # the exploration's (temperature, count bonus) over the skills tried fewer times, so that
    # the one judged on a single unlucky run is tried again rather than a third skill whose
    # value is merely less bad (seed 108, drawing from every skill: a rest under energy, 12
    # times, where the recharge tried once waited). Alpha's schedule is the robot's,
    # counted over every state, so a state it seldom visits (energy: about 10 of some 55
    # choices in 1,000 iterations) reached it with a skill tried once or never, and the
    # near-greedy draw never tried it again: held-out seeds 205 (recharging never tried under
    # energy) and 208 (one dock search that never found the dock, -0.18) chased under energy
    # for 200 iterations, seed 208 to a flat battery. 0: every state exploits with alpha.
    exploitation_min_tries: int = 0
    # Until the exploitation phase, each skill is drawn at its value plus this bonus over
    # the square root of 1 + the updates its (target, state, action) has had (count-based
    # exploration, as in MBIE-EB, Strehl and Littman 2008), so that a skill judged on one
    # unlucky run (a dock search that never found the dock) is tried again before its value
    # is final. 0: the draw sees the values alone (seed 001).
    count_bonus: float = 0.0
    # What Boltzmann exploration draws from: every skill once, valued at its best (target,
    # action) pair, so that a skill every target's table holds (rest) is not drawn once per
    # target; or ("pairs") every pair. Measured (README, "The DMS"): 12 seeds x 1,000
    # iterations, the learned DMS's median wellbeing 0.874 over pairs, 0.879 over skills
    # (mean 0.851, 0.869; better on 9 of 12 seeds).
    boltzmann_over: str = "skills"
    initial_q: float = 1.0
    # Experience replay (Lin 1992; Dyna-style): after each update, every stored transition is
    # applied again this many times with the current alpha, so that a value learned in one
    # state reaches the states that lead to it within the few choices a run has (a skill
    # runs tens of iterations: about 35 choices in 1,000). 0: seed 001's single update.
    replay_sweeps: int = 0
    replay_capacity: int = 200    # the newest transitions kept for replay
    # False: each sweep applies the stored transitions one after the other, so at a high
    # alpha a (state, action)'s value is about its newest run's. True: each sweep moves
    # every stored (target, state, action) towards the mean of its stored runs' targets
    # (r + gamma V), so that one unlucky run (a recharge that never found the dock) counts
    # as one run among its kind's, not as the last word (fitted Q iteration on the replay
    # buffer, Ernst et al. 2005).
    replay_average: bool = False
    # The value of a state (V, and each side of the collateral term) is the best of the
    # actions available there: a blocked skill (recharging with a full battery) is no
    # potential action (seed 001: "potential actions are restricted by that state"). True:
    # the best of every action, blocked or not, as before. Measured (README, "The DMS"): with
    # Q values from 0 a recharge valued in a state with a full battery made resting there
    # look worth the recharge it could not do, and the robot rested under play for 700+
    # iterations on 3 of 12 held-out seeds.
    value_includes_blocked: bool = False
    # What a (target, state, action) never updated is worth where values are read: in V (and
    # the collateral term), in the greedy policy and in the exploitation phase's draw.
    # "initial": its initial value, as seed 001. "tried_mean": the mean of the values tried in
    # that state (the initial value where none was), so that a skill never tried there is
    # neither the best nor the worst of it: with rewards below the initial 0, an untried
    # skill had been the greedy choice in states visited a few times (bench/dms.py,
    # states_disagreeing_never_tried). The exploration's draw keeps the initial value, so
    # untried skills are still drawn first.
    untried: str = "initial"
    # False: the prior is read in the greedy policy and the exploitation draw only, V keeps
    # the initial value. Measured (README, "The DMS"): in V the prior makes a state whose
    # tried skills all lose worth as much as them, so every value there tends to r / (1 -
    # gamma), ten times the reward, and on 3 of the held-out seeds 100-111 the robot rested
    # under energy or play for most of the run (flat battery 482 iterations, none before).
    untried_in_value: bool = True

    def __post_init__(self) -> None:
        check_range("gamma", self.gamma, 0.0, 1.0)
        check_range("alpha_start", self.alpha_start, 0.0, 1.0)
        check_range("alpha_min", self.alpha_min, 0.0, 1.0)
        check_range("alpha_hold_updates", self.alpha_hold_updates, 0)
        check_range("alpha_decay", self.alpha_decay, 0.0, 1.0)
        check_range("temperature", self.temperature, 1e-6)
        check_range("exploitation_temperature", self.exploitation_temperature, 0.0)
        check_range("count_bonus", self.count_bonus, 0.0)
        check_range("exploitation_count_bonus", self.exploitation_count_bonus, 0.0)
        if self.exploitation_count_bonus and not self.exploitation_learns:
            raise ValueError("exploitation_count_bonus: explores for nothing while the exploitation phase's "
                             "values are final; set exploitation_learns = true")
        check_range("exploitation_min_tries", self.exploitation_min_tries, 0)
        if self.exploitation_min_tries and not self.exploitation_learns:
            raise ValueError("exploitation_min_tries: a state that explores on must learn from it, while the "
                             "exploitation phase's values are final; set exploitation_learns = true")
        check_range("replay_sweeps", self.replay_sweeps, 0)
        check_range("replay_capacity", self.replay_capacity, 1)
        check_choice("boltzmann_over", self.boltzmann_over, list(BOLTZMANN_OVER))
        check_choice("untried", self.untried, list(UNTRIED))


Allowed = dict[str, list[int]]   # per target, the indices of the actions available in a state
# (target, action, state, next state, reward, allowed, next allowed, discount): one update,
# for replay.
Transition = tuple[str, int, dict[str, int], dict[str, int], float, Allowed | None, Allowed | None, float]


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
    transitions: list[Transition] = field(default_factory=list)   # the newest updates, for replay
    visits: dict[str, np.ndarray] = field(default_factory=dict)    # updates per (state, action), per target

    def __post_init__(self) -> None:
        for target in self.n_states:
            shape = (self.n_states[target], self.n_actions[target])
            if target not in self.q:
                self.q[target] = np.full(shape, self.config.initial_q)
            if target not in self.visits:
                self.visits[target] = np.zeros(shape, dtype=np.int64)
        self.alpha = self.alpha or self.config.alpha_start
        self.temperature = self.temperature or self.config.temperature

    def update(self, target: str, action: int, state: dict[str, int], next_state: dict[str, int],
               reward: float, allowed: Allowed | None = None,
               next_allowed: Allowed | None = None, discount: float | None = None) -> float:
        """Algorithm 3.1 for one executed (target, action); returns the new Q value.
        ``allowed`` and ``next_allowed``: per target, the actions available in ``state`` and
        in ``next_state`` (None: every action), over which their values are taken.
        ``discount``: what the next state's value is discounted by (None: ``gamma``; a
        semi-Markov update passes gamma to the power of the action's duration)."""
        if not math.isfinite(reward):
            raise ValueError(f"reward: must be finite, got {reward}")
        c = self.config
        discount = c.gamma if discount is None else discount
        if not 0.0 <= discount <= 1.0:
            raise ValueError(f"discount: must be in [0, 1], got {discount}")
        if c.value_includes_blocked:
            allowed = next_allowed = None
        if self.exploiting and not c.exploitation_learns:
            new_q = self.q[target][state[target], action]
        else:
            new_q = self._apply(target, action, state, next_state, reward, allowed, next_allowed, discount)
            if c.replay_sweeps:
                self.transitions.append((target, action, dict(state), dict(next_state), float(reward),
                                         allowed, next_allowed, discount))
                del self.transitions[:-c.replay_capacity]
                for _ in range(c.replay_sweeps):
                    if c.replay_average:
                        self._sweep_average()
                    else:
                        for t in self.transitions:
                            self._apply(*t)
                new_q = self.q[target][state[target], action]
        self.visits[target][state[target], action] += 1
        self.updates += 1
        if self.updates > c.alpha_hold_updates:
            self.alpha = max(c.alpha_min, self.alpha * c.alpha_decay)
        self.temperature = max(self.config.temperature_min, self.temperature * self.config.temperature_decay)
        return float(new_q)

    def _apply(self, target: str, action: int, state: dict[str, int], next_state: dict[str, int],
               reward: float, allowed: Allowed | None, next_allowed: Allowed | None, discount: float) -> float:
        """Equation 3.9 with the collateral effects, at the current alpha."""
        q = self.q[target][state[target], action]
        new_q = (1 - self.alpha) * q + self.alpha * self._target(target, state, next_state, reward, allowed,
                                                                  next_allowed, discount)
        self.q[target][state[target], action] = new_q
        return float(new_q)

    def _target(self, target: str, state: dict[str, int], next_state: dict[str, int], reward: float,
                allowed: Allowed | None, next_allowed: Allowed | None, discount: float) -> float:
        """r + discount V, V being the next state's value plus the collateral effects."""
        collateral = 0.0
        for other in self.q:
            if other == target:
                continue
            collateral += self._value(other, next_state, next_allowed) - self._value(other, state, allowed)
        return reward + discount * (self._value(target, next_state, next_allowed) + collateral)

    def _sweep_average(self) -> None:
        """One replay sweep of ``replay_average``: every stored (target, state, action) moves
        towards the mean target of its stored transitions, all from the same Q values."""
        targets: dict[tuple[str, int, int], list[float]] = {}
        for target, action, state, next_state, reward, allowed, next_allowed, discount in self.transitions:
            targets.setdefault((target, state[target], action), []).append(
                self._target(target, state, next_state, reward, allowed, next_allowed, discount))
        for (target, s, a), ys in targets.items():
            self.q[target][s, a] = (1 - self.alpha) * self.q[target][s, a] + self.alpha * float(np.mean(ys))

    def row(self, target: str, state: dict[str, int], in_value: bool = False) -> np.ndarray:
        """Q_target(state, .) as values are read (``untried``): untried actions at the prior
        (``in_value``: read for V, where ``untried_in_value`` says whether the prior applies)."""
        row = self.q[target][state[target]]
        if self.config.untried == "initial" or (in_value and not self.config.untried_in_value):
            return row
        untried = self.visits[target][state[target]] == 0
        if not untried.any():
            return row
        return np.where(untried, self.prior(state), row)

    def prior(self, state: dict[str, int]) -> float:
        """The mean of the values tried in ``state`` over every target (the initial value
        where none was tried)."""
        tried = [table[state[t]][self.visits[t][state[t]] > 0] for t, table in self.q.items()]
        values = np.concatenate(tried) if tried else np.zeros(0)
        return float(values.mean()) if values.size else self.config.initial_q

    def _value(self, target: str, state: dict[str, int], allowed: Allowed | None) -> float:
        """max_a Q_target(state, a) over the available actions (0 where none is)."""
        row = self.row(target, state, in_value=True)
        if allowed is None:
            return float(row.max())
        actions = allowed.get(target, range(len(row)))
        return float(row[list(actions)].max()) if len(actions) else 0.0

    @property
    def exploiting(self) -> bool:
        """The exploitation phase: alpha has reached its minimum; the Q values are final
        unless ``exploitation_learns``."""
        c = self.config
        return c.exploit_at_min and self.updates > c.alpha_hold_updates and self.alpha <= c.alpha_min

    def choose(self, state: dict[str, int], rng: np.random.Generator,
               allowed: Allowed | None = None,
               skills: list[list[tuple[str, int]]] | None = None) -> tuple[str, int]:
        """A (target, action) by Boltzmann exploration over every target's actions, or
        (``boltzmann_over = "skills"`` and ``skills``, each skill's (target, action) pairs)
        over the skills, each drawn at its best pair's value and acted on that pair."""
        if skills is not None and self.config.boltzmann_over == "skills":
            groups = [g for g in skills if g]
        else:
            groups = [[(target, a)] for target, table in self.q.items()
                      for a in (range(table.shape[1]) if allowed is None else allowed.get(target, []))]
        if not groups:
            raise ValueError("choose: no action is allowed")
        exploiting = self.exploiting
        if exploiting and self.config.exploitation_min_tries:
            short = [g for g in groups if self._tries(state, g) < self.config.exploitation_min_tries]
            if short:
                exploiting, groups = False, short
        # Exploring, untried actions keep their initial value (drawn first); exploiting, they
        # are read as everywhere else.
        rows = {t: (self.row(t, state) if exploiting else self.q[t][state[t]]) for t in self.q}
        best = [max(g, key=lambda ta: rows[ta[0]][ta[1]]) for g in groups]
        v = np.array([rows[t][a] for t, a in best])
        bonus = self.config.exploitation_count_bonus if exploiting else self.config.count_bonus
        if bonus:
            v = v + bonus / np.sqrt(1.0 + np.array([self.visits[t][state[t], a] for t, a in best]))
        if exploiting and self.config.exploitation_temperature > 0:
            temperature, scale = self.config.exploitation_temperature, self._spread(v)
        else:
            temperature, scale = self.temperature, self._scale(v)
        p = np.exp((v - v.max()) / (temperature * scale))
        p /= p.sum()
        return best[int(rng.choice(len(best), p=p))]

    def _tries(self, state: dict[str, int], group: list[tuple[str, int]]) -> int:
        """The updates a skill (its pairs' summed) has had in ``state``."""
        return sum(int(self.visits[t][state[t], a]) for t, a in group)

    def _scale(self, values: np.ndarray) -> float:
        """What the temperature is a fraction of: 1, or the values' spread (relative)."""
        return self._spread(values) if self.config.temperature_relative else 1.0

    @staticmethod
    def _spread(values: np.ndarray) -> float:
        """Best minus worst value; infinite when they are equal, so that they are drawn alike."""
        spread = float(values.max() - values.min())
        return spread if spread > 1e-12 else math.inf

    def greedy(self, state: dict[str, int], allowed: Allowed | None = None) -> tuple[str, int]:
        """The (target, action) valued most in ``state`` (values read as ``untried`` says; of
        equal values, a tried one)."""
        pairs = [(t, a) for t, table in self.q.items()
                 for a in (range(table.shape[1]) if allowed is None else allowed.get(t, []))]
        if not pairs:
            raise ValueError("greedy: no action is allowed")
        rows = {t: self.row(t, state) for t in self.q}
        return max(pairs, key=lambda ta: (rows[ta[0]][ta[1]], self.visits[ta[0]][state[ta[0]], ta[1]] > 0))
