"""What a run of the DMS did, for its summary and the DMS benchmark: skills chosen under
each motivation, wellbeing over time, iterations with a flat battery, skill switches, and
the greedy Q policy in every state visited against the hand-written oracle's choice."""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

from services.dms.core import Dms


@dataclass
class DmsRecord:
    block: int = 10                       # wellbeing is kept as sums per block of iterations
    flat_below: float = 0.001             # battery at or below this is flat
    iterations: int = 0
    skill_iterations: Counter = field(default_factory=Counter)   # (motivation, skill) -> iterations
    switches: int = 0
    flat_battery: int = 0
    visited: dict[tuple, str] = field(default_factory=dict)      # Q state -> dominant motivation
    visits: Counter = field(default_factory=Counter)               # Q state -> iterations spent in it
    # Q state -> the drives of its newest iterations and the targets the robot was at and saw (with
    # the DMS's drive model only: its choice depends on them, not on the state alone); the
    # newest visited_kept per state, so that a robot's lifelong DMS does not grow without bound
    visited_drives: dict[tuple, deque] = field(default_factory=dict)
    visited_kept: int = 5000
    exploiting_from: int | None = None    # the iteration the exploitation phase began (alpha at its minimum)
    planning_from: int | None = None      # the iteration the drive model began to choose (values = "drive_model")
    # Q state -> Counter of the learned policy's choices there (Dms.policy_choice: the skill
    # and the oracle's skill at the same moment): what the robot chose, beside what the
    # greedy rows say the final values would choose.
    choices: dict[tuple, Counter] = field(default_factory=dict)
    _sums: list[float] = field(default_factory=list)
    # The same per block of Dms.comfort: what the Q update's reward is made of (wellbeing
    # itself at reward_exponent 1), so that a run can be scored as the learner scores it.
    _comfort_sums: list[float] = field(default_factory=list)
    _last_skill: str | None = None

    def add(self, dms: Dms, motivation: str, skill: str, state: dict[str, int], battery: float | None) -> None:
        if self.iterations % self.block == 0:
            self._sums.append(0.0)
            self._comfort_sums.append(0.0)
        self._sums[-1] += dms.wellbeing()
        self._comfort_sums[-1] += dms.comfort()
        self.iterations += 1
        self.skill_iterations[(motivation, skill)] += 1
        if self._last_skill is not None and skill != self._last_skill:
            self.switches += 1
        self._last_skill = skill
        if battery is not None and battery <= self.flat_below:
            self.flat_battery += 1
        key = tuple(sorted(state.items()))
        self.visited[key] = motivation
        self.visits[key] += 1
        if dms.model is not None:
            kept = self.visited_drives.setdefault(key, deque(maxlen=self.visited_kept))
            kept.append((dict(dms.drives), dms.at, dms.view))
        if self.exploiting_from is None and dms.q.exploiting:
            self.exploiting_from = self.iterations
        if self.planning_from is None and dms.planning:
            self.planning_from = self.iterations
        if dms.policy_choice is not None:
            self.choices.setdefault(key, Counter())[dms.policy_choice] += 1

    def mean_wellbeing(self, start: float, end: float) -> float | None:
        """Mean wellbeing over the fraction [start, end) of the run, at block resolution."""
        return self._mean(self._sums, start, end)

    def mean_comfort(self, start: float, end: float) -> float | None:
        """Mean :meth:`Dms.comfort` over the fraction [start, end) of the run."""
        return self._mean(self._comfort_sums, start, end)

    def _mean(self, sums: list[float], start: float, end: float) -> float | None:
        n = len(sums)
        lo, hi = int(round(start * n)), int(round(end * n))
        if hi <= lo:
            return None
        counts = [min(self.block, self.iterations - i * self.block) for i in range(lo, hi)]
        return sum(sums[lo:hi]) / max(sum(counts), 1)

    def policy(self, dms: Dms) -> list[dict]:
        """The greedy Q policy in each visited state, beside the oracle's choice there, with
        the Q updates the greedy skill has had in that state (0: it was never tried there, and
        it is greedy on its initial value). Once the drive model plans (values =
        "drive_model"), the greedy choice depends on the drives: a row holds the skill the
        planned values choose most often at the drives of the iterations in that state (the
        newest ``visited_kept``), the oracle's most frequent choice at the same drives, both
        with the skills blocked there (and the planned values at the targets the robot was
        at), and the runs the model holds of the former as its updates. Each row also has the
        share of the state's iterations on which the two choose the same (``agreeing``; with
        the Q tables 1 or 0) and how much more the learner values its choice than the
        oracle's (``value_gap``, in the Q update's reward; with the drive model the mean over
        those iterations): a small gap is a near tie. Beside what the final values would
        choose, each row gives what the learned policy chose there (the drive model once it
        planned, the Q tables once they exploited; exploration left out): its ``choices``,
        the most frequent of them (``chosen``, None without any) and how many were the
        oracle's at that moment (``choices_agreeing``)."""
        rows = []
        for state, motivation in sorted(self.visited.items()):
            s = dict(state)
            in_view = {t: bool(v % 2) for t, v in s.items()} if dms.config.state_in_view else {}
            if dms.planning:
                greedy, oracle, updates, agreeing, gap = dms.planned(self.visited_drives[state], motivation)
            else:
                greedy = dms.greedy(s)
                oracle, updates = dms.oracle(motivation), dms.updates(s, greedy)
                agreeing, gap = float(greedy == oracle), dms.q_value(s, greedy) - dms.q_value(s, oracle)
            made = self.choices.get(state, Counter())
            chosen = Counter()
            for (mine, _), n in made.items():
                chosen[mine] += n
            rows.append({"motivation": motivation, "in_view": in_view, "level": dms.state_level(s),
                         "greedy": greedy, "oracle": oracle, "greedy_updates": updates,
                         "iterations": self.visits[state], "agreeing": agreeing, "value_gap": gap,
                         # The learned policy's own choices in the state: how many, the most
                         # frequent, and how many of them were the oracle's at that moment.
                         "choices": sum(made.values()),
                         "chosen": chosen.most_common(1)[0][0] if chosen else None,
                         "choices_agreeing": sum(n for (mine, theirs), n in made.items() if mine == theirs)})
        return rows

    def summary(self, dms: Dms) -> dict:
        policy = self.policy(dms)
        per_motivation: dict[str, dict[str, int]] = {}
        for (motivation, skill), n in sorted(self.skill_iterations.items()):
            per_motivation.setdefault(motivation, {})[skill] = n
        agreement = sum(r["greedy"] == r["oracle"] for r in policy) / len(policy) if policy else None
        # The same by iterations: the share of the visited iterations on which the learner's
        # choice would be the oracle's (each state's share weighted by its iterations).
        spent = sum(r["iterations"] for r in policy)
        by_iteration = sum(r["agreeing"] * r["iterations"] for r in policy) / spent if spent else None
        # The share of the learned policy's own choices that were the oracle's.
        chose = sum(r["choices"] for r in policy)
        by_choice = sum(r["choices_agreeing"] for r in policy) / chose if chose else None
        rewards: dict[str, dict[str, dict]] = {}
        for (motivation, skill), (n, total, ran) in sorted(dms.outcomes.items()):
            rewards.setdefault(motivation, {})[skill] = {"runs": int(n), "mean_reward": total / n,
                                                         "mean_iterations": ran / n}
        endings: dict[str, dict[str, int]] = {}
        for (skill, why), n in sorted(dms.endings.items()):
            endings.setdefault(skill, {})[why] = int(n)
        return {"iterations": self.iterations, "skills_per_motivation": per_motivation,
                "wellbeing": {"first_third": self.mean_wellbeing(0, 1 / 3),
                              "last_third": self.mean_wellbeing(2 / 3, 1),
                              "second_half": self.mean_wellbeing(0.5, 1)},
                "comfort": {"second_half": self.mean_comfort(0.5, 1)},
                "flat_battery_iterations": self.flat_battery,
                "skill_switches_per_100": 100.0 * self.switches / max(self.iterations, 1),
                "q_updates": dms.q.updates, "alpha": dms.q.alpha,
                "exploiting_from_iteration": self.exploiting_from,
                "planning_from_iteration": self.planning_from,
                "greedy_policy": policy, "policy_agreement": agreement,
                "iteration_agreement": by_iteration, "choice_agreement": by_choice,
                # The reward (Dms.comfort's change) of each skill run that ended, by the
                # motivation it was chosen under: what Q-learning learns from.
                "skill_rewards": rewards, "skill_endings": endings}


def report(summary: dict) -> list[str]:
    """The DMS's lines of a run's closing summary."""
    lines = []
    if summary.get("skills_per_motivation"):
        lines.append("skills chosen per motivation (iterations): " + "; ".join(
            f"{m}: " + ", ".join(f"{s} {n}" for s, n in skills.items())
            for m, skills in summary["skills_per_motivation"].items()))
    w = summary.get("wellbeing", {})
    if w.get("first_third") is not None and w.get("last_third") is not None:
        lines.append(f"wellbeing: first third {w['first_third']:.2f}, last third {w['last_third']:.2f}")
    if summary.get("skill_endings"):
        lines.append("skill runs ended by: " + "; ".join(
            f"{skill}: " + ", ".join(f"{why} {n}" for why, n in whys.items())
            for skill, whys in summary["skill_endings"].items()))
    if summary.get("policy") == "q" and summary.get("greedy_policy"):
        lines.append("greedy Q policy (state -> skill; oracle): " + "; ".join(
            f"{r['motivation']}" + (f"@{r['level']}" if r.get("level") else "")
            + "".join(f"+{t}" for t, v in r["in_view"].items() if v)
            + f" -> {r['greedy']} ({r['oracle']})" for r in summary["greedy_policy"]))
    return lines
