"""Object Q-learning (seed 001, Algorithm 3.1) on an environment no one here wrote, and the
collateral term changing the learned choice."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from services.dms.qlearning import ObjectQLearning, QConfig


def train_frozenlake(map_name: str, episodes: int, seed: int = 0):
    env = gym.make("FrozenLake-v1", map_name=map_name, is_slippery=False)
    n_s, n_a = env.observation_space.n, env.action_space.n
    ql = ObjectQLearning(QConfig(gamma=0.95, alpha_start=0.9, alpha_min=0.1, alpha_decay=0.9999,
                                 temperature=0.5, temperature_min=0.01, temperature_decay=0.9995, initial_q=1.0),
                         {"lake": n_s}, {"lake": n_a})
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        s, _ = env.reset(seed=seed + episode)
        for _ in range(200):
            _, a = ql.choose({"lake": s}, rng)
            s2, r, terminated, truncated, _ = env.step(a)
            if terminated:  # no future beyond the end of an episode
                ql.q["lake"][s2] = 0.0
            ql.update("lake", a, {"lake": s}, {"lake": s2}, float(r))
            s = s2
            if terminated or truncated:
                break
    return env, ql


@pytest.mark.parametrize("map_name, optimal_steps, episodes", [("4x4", 6, 3000), ("8x8", 14, 6000)])
def test_single_target_solves_frozenlake_to_its_optimum(map_name, optimal_steps, episodes):
    env, ql = train_frozenlake(map_name, episodes)
    s, _ = env.reset(seed=123)
    for steps in range(1, 100):
        _, a = ql.greedy({"lake": s})
        s, r, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    assert r == 1.0 and steps == optimal_steps  # the shortest path to the goal


def test_update_is_algorithm_3_1():
    ql = ObjectQLearning(QConfig(gamma=0.5, alpha_start=0.5, alpha_decay=1.0), {"ball": 2, "dock": 2},
                         {"ball": 2, "dock": 2})
    ql.q["dock"][:] = [[3.0, 1.0], [0.5, 2.0]]
    ql.q["ball"][1] = [4.0, 0.0]
    # executed action 0 with the ball in state 0 -> 1; the dock's state went 0 -> 1
    new = ql.update("ball", 0, {"ball": 0, "dock": 0}, {"ball": 1, "dock": 1}, reward=0.2)
    collateral = 2.0 - 3.0
    assert new == pytest.approx(0.5 * 1.0 + 0.5 * (0.2 + 0.5 * (4.0 + collateral)))


def test_the_collateral_term_changes_the_learned_choice():
    """Two ways to play with the ball give the same reward, but one of them also moves the
    dock into a state whose best value is low (say, it knocks the dock out of reach). The
    collateral term must make the learner prefer the other; without the dock's table (the
    term is zero) both look the same."""
    def learn(with_dock: bool):
        n_states = {"ball": 1, "dock": 2} if with_dock else {"ball": 1}
        n_actions = {"ball": 2, "dock": 1} if with_dock else {"ball": 2}
        ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=0.5, alpha_decay=1.0), n_states, n_actions)
        if with_dock:
            ql.q["dock"][:] = [[1.0], [-5.0]]   # dock state 1 is bad for everything dock-related
        for _ in range(200):
            for action in (0, 1):
                dock_after = 1 if action == 1 else 0
                state, nxt = {"ball": 0, "dock": 0}, {"ball": 0, "dock": dock_after}
                ql.update("ball", action, state, nxt, reward=1.0)
        return ql.q["ball"][0]

    without = learn(with_dock=False)
    assert without[0] == pytest.approx(without[1])
    q = learn(with_dock=True)
    assert q[0] > q[1] + 1.0


def test_boltzmann_prefers_higher_values_and_alpha_decays_to_its_minimum():
    ql = ObjectQLearning(QConfig(temperature=0.1, alpha_start=0.9, alpha_min=0.2, alpha_decay=0.5,
                                 alpha_hold_updates=0),
                         {"ball": 1, "dock": 1}, {"ball": 2, "dock": 1})
    ql.q["ball"][0] = [2.0, 1.0]
    picks = [ql.choose({"ball": 0, "dock": 0}, np.random.default_rng(i)) for i in range(200)]
    assert picks.count(("ball", 0)) > 180
    for _ in range(10):
        ql.update("dock", 0, {"ball": 0, "dock": 0}, {"ball": 0, "dock": 0}, 0.0)
    assert ql.alpha == 0.2
    with pytest.raises(ValueError, match="reward: must be finite"):
        ql.update("dock", 0, {"ball": 0, "dock": 0}, {"ball": 0, "dock": 0}, float("nan"))


def test_alpha_holds_high_then_decays_to_the_minimum_where_q_values_stop_changing():
    """Seed 001: an exploration phase at the highest learning rate, a decay, then the
    exploitation phase in which the learned values are final."""
    ql = ObjectQLearning(QConfig(alpha_start=0.8, alpha_min=0.1, alpha_decay=0.5, alpha_hold_updates=5),
                         {"ball": 1}, {"ball": 1})
    s = {"ball": 0}
    alphas = []
    for _ in range(5):
        ql.update("ball", 0, s, s, 1.0)
        alphas.append(ql.alpha)
    assert alphas == [0.8] * 5 and not ql.exploiting
    while not ql.exploiting:
        before = ql.alpha
        ql.update("ball", 0, s, s, 1.0)
        assert ql.alpha <= before
    assert ql.alpha == 0.1 and ql.updates == 5 + 3   # 0.8 -> 0.4 -> 0.2 -> 0.1
    frozen = ql.q["ball"].copy()
    for reward in (5.0, -5.0):
        assert ql.update("ball", 0, s, s, reward) == frozen[0, 0]
    assert (ql.q["ball"] == frozen).all()
    lifelong = ObjectQLearning(QConfig(alpha_min=0.1, alpha_decay=0.5, alpha_hold_updates=0, exploit_at_min=False),
                               {"ball": 1}, {"ball": 1})
    for _ in range(10):
        lifelong.update("ball", 0, s, s, 1.0)
    before = float(lifelong.q["ball"][0, 0])
    assert not lifelong.exploiting and lifelong.update("ball", 0, s, s, 9.0) > before  # still learning at alpha_min


@pytest.mark.parametrize("sweeps, preferred", [(0, "stay"), (5, "go")])
def test_replay_carries_a_delayed_reward_back_within_a_few_choices(sweeps, preferred):
    """State 0: "stay" pays a little at once; "go" pays nothing but leads to state 1, where
    the next choice pays much (a recharge that pays off only once the battery is full). Seen
    once each, the single update of seed 001 prefers staying; replaying the stored
    transitions carries state 1's value back to "go"."""
    ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=0.5, alpha_decay=1.0, initial_q=0.0,
                                 replay_sweeps=sweeps), {"dock": 2}, {"dock": 2})
    stay, go = 0, 1
    for action, s, s2, r in [(stay, 0, 0, 0.05), (go, 0, 1, 0.0), (go, 1, 0, 1.0), (stay, 0, 0, 0.05)]:
        ql.update("dock", action, {"dock": s}, {"dock": s2}, r)
    assert ql.greedy({"dock": 0}) == ("dock", {"stay": stay, "go": go}[preferred])
    assert len(ql.transitions) == (4 if sweeps else 0)


def test_replay_keeps_the_newest_transitions_and_stops_when_exploiting():
    c = QConfig(alpha_start=0.5, alpha_min=0.4, alpha_hold_updates=0, alpha_decay=0.5, replay_sweeps=1,
                replay_capacity=3)
    ql = ObjectQLearning(c, {"dock": 1}, {"dock": 1})
    ql.update("dock", 0, {"dock": 0}, {"dock": 0}, 0.1)    # alpha 0.5 -> 0.4: the minimum
    frozen = ql.q["dock"].copy()
    for r in (0.2, 0.3, 0.4, 0.5):
        ql.update("dock", 0, {"dock": 0}, {"dock": 0}, r)   # exploiting: nothing changes, nothing stored
    assert (ql.q["dock"] == frozen).all() and len(ql.transitions) == 1
    ql2 = ObjectQLearning(QConfig(alpha_decay=1.0, replay_sweeps=1, replay_capacity=3), {"dock": 1}, {"dock": 1})
    for r in (0.1, 0.2, 0.3, 0.4, 0.5):
        ql2.update("dock", 0, {"dock": 0}, {"dock": 0}, r)
    assert [t[4] for t in ql2.transitions] == [0.3, 0.4, 0.5]


@pytest.mark.parametrize("initial_q, preferred", [(1.0, "untried"), (0.0, "chase")])
def test_values_initialised_above_what_a_skill_earns_make_the_greedy_choice_the_untried_one(initial_q, preferred):
    """Seed 001 starts every Q value at 1. The DMS's rewards are changes of wellbeing of a few
    hundredths, so a skill that earned +0.05 is valued (1 - a) 1 + a (0.05 + 0.9 * 1) < 1, below
    every skill not tried yet: with about 35 choices a run for 36 values, most are untried and
    the greedy policy is "what was tried least". Started at 0, the skill that paid is preferred."""
    ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=0.9, alpha_decay=1.0, initial_q=initial_q),
                         {"ball": 1}, {"ball": 3})
    chase, rest, untried = 0, 1, 2
    s = {"ball": 0}
    ql.update("ball", chase, s, s, 0.05)
    ql.update("ball", rest, s, s, -0.04)
    assert ql.greedy(s) == ("ball", {"chase": chase, "untried": untried}[preferred])


@pytest.mark.parametrize("includes_blocked, preferred", [(True, "rest"), (False, "chase")])
def test_a_blocked_skill_does_not_lend_its_value_to_the_state(includes_blocked, preferred):
    """With a full battery, recharging is blocked, but its table still holds what a recharge
    once earned in that state. Valued over every action, resting there (which leaves the
    battery full) borrows that value and beats a chase not tried yet, run after run; valued
    over the actions available, resting is worth what it earns, below the untried chase."""
    ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=0.9, alpha_decay=1.0, initial_q=0.0,
                                 value_includes_blocked=includes_blocked), {"dock": 1, "ball": 1},
                         {"dock": 2, "ball": 1})
    recharge, rest, chase = 0, 1, 0
    s = {"dock": 0, "ball": 0}
    ql.q["dock"][0, recharge] = 0.5                          # a recharge paid here before
    full = {"dock": [rest], "ball": [chase]}                 # now the battery is full
    for _ in range(3):
        ql.update("dock", rest, s, s, -0.02, allowed=full, next_allowed=full)
    rest_value, chase_value = ql.q["dock"][0, rest], ql.q["ball"][0, chase]
    assert (rest_value > chase_value) == (preferred == "rest")


@pytest.mark.parametrize("over, rest_share", [("pairs", 2 / 3), ("skills", 1 / 2)])
def test_a_skill_both_tables_hold_is_drawn_once_over_skills(over, rest_share):
    """Rest is an action of the ball's table and of the dock's: drawn over pairs it has two
    tickets against chase's one; drawn over skills, one, at its better table's value."""
    ql = ObjectQLearning(QConfig(temperature=1.0, boltzmann_over=over), {"ball": 1, "dock": 1},
                         {"ball": 2, "dock": 1})
    skills = [[("ball", 0)], [("ball", 1), ("dock", 0)]]  # chase; rest (ball's, dock's)
    ql.q["dock"][0, 0] = 0.9                               # the dock's rest is worth less
    rng = np.random.default_rng(0)
    picks = [ql.choose({"ball": 0, "dock": 0}, rng, skills=skills) for _ in range(3000)]
    rests = sum(p != ("ball", 0) for p in picks) / len(picks)
    assert rests == pytest.approx(rest_share, abs=0.05)
    if over == "skills":
        assert ("dock", 0) not in picks   # the skill is acted on its best pair


def test_an_unknown_boltzmann_choice_is_refused():
    with pytest.raises(ValueError, match="boltzmann_over"):
        QConfig(boltzmann_over="targets")


@pytest.mark.parametrize("scale", [0.01, 1.0, 100.0])
def test_a_relative_temperature_draws_alike_whatever_the_rewards_scale(scale):
    """Relative: the best skill is drawn exp(1 / temperature) times as often as the worst,
    whether the values are hundredths apart or hundreds; absolute, hundredths are near
    random."""
    def shares(relative: bool) -> np.ndarray:
        ql = ObjectQLearning(QConfig(temperature=0.5, temperature_relative=relative), {"ball": 1}, {"ball": 3})
        ql.q["ball"][0] = np.array([1.0, 0.5, 0.0]) * scale
        rng = np.random.default_rng(0)
        picks = [ql.choose({"ball": 0}, rng)[1] for _ in range(4000)]
        return np.bincount(picks, minlength=3) / len(picks)

    expected = np.exp(np.array([1.0, 0.5, 0.0]) / 0.5)
    assert shares(True) == pytest.approx(expected / expected.sum(), abs=0.03)
    if scale == 0.01:
        assert shares(False) == pytest.approx([1 / 3] * 3, abs=0.04)


def test_a_relative_temperature_draws_equal_values_alike():
    ql = ObjectQLearning(QConfig(temperature_relative=True, initial_q=0.0), {"ball": 1}, {"ball": 2})
    rng = np.random.default_rng(0)
    picks = [ql.choose({"ball": 0}, rng)[1] for _ in range(2000)]
    assert sum(picks) / len(picks) == pytest.approx(0.5, abs=0.04)


def test_the_exploitation_temperature_sharpens_the_draw_only_once_the_q_values_are_final():
    """Values a hundredth apart: drawn near random while exploring (temperature 0.2 in the
    rewards' units), and the best nearly always once alpha is at its minimum."""
    ql = ObjectQLearning(QConfig(alpha_hold_updates=0, alpha_decay=0.5, alpha_min=0.05, initial_q=0.0,
                                 exploitation_temperature=0.1), {"ball": 1}, {"ball": 2})
    s = {"ball": 0}

    def share_of_best() -> float:
        ql.q["ball"][0] = [0.01, 0.0]
        rng = np.random.default_rng(0)
        return sum(ql.choose(s, rng)[1] == 0 for _ in range(2000)) / 2000

    assert not ql.exploiting
    assert share_of_best() == pytest.approx(np.exp(0.05) / (1 + np.exp(0.05)), abs=0.04)
    while not ql.exploiting:
        ql.update("ball", 1, s, s, 0.0)
    assert share_of_best() > 0.99


@pytest.mark.parametrize("learns", [False, True])
def test_exploiting_an_overvalued_skill_corrects_it_only_where_the_phase_learns(learns):
    """Alpha reached its minimum while skill 0 (a chase under energy: short runs that each cost
    a little and leave the robot where it was) still looked better than skill 1 (a recharge).
    The exploitation draw then runs skill 0 nearly every time. With values final it stays the
    choice for good; learning at alpha_min, its runs pull its value down to what staying in the
    state costs (-0.01 / (1 - 0.9) = -0.1) and skill 1 takes over."""
    ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=0.05, alpha_hold_updates=0, alpha_min=0.05,
                                 initial_q=0.0, exploitation_temperature=0.02, replay_sweeps=2,
                                 exploitation_learns=learns), {"dock": 1}, {"dock": 2})
    s = {"dock": 0}
    ql.update("dock", 1, s, s, -0.005)   # alpha is at its minimum from the first update on
    ql.q["dock"][0] = [-0.01, -0.05]      # as an unlucky early run had left them
    rng = np.random.default_rng(0)
    chosen = []
    for _ in range(80):
        _, action = ql.choose(s, rng)
        chosen.append(action)
        ql.update("dock", action, s, s, -0.01 if action == 0 else -0.005)
    assert ql.exploiting
    if learns:
        assert chosen[:5] == [0] * 5 and chosen[-10:] == [1] * 10
        assert ql.q["dock"][0, 0] < -0.05
    else:
        assert chosen == [0] * 80 and ql.q["dock"][0].tolist() == [-0.01, -0.05]


@pytest.mark.parametrize("bonus", [0.0, 0.3])
def test_a_count_bonus_draws_a_skill_judged_on_one_run_again_until_its_value_is_final(bonus):
    """Skill 1 was judged on one unlucky run (0.2 below skill 0, tried 24 times): without a
    bonus it is drawn about exp(-1) as often as skill 0 at temperature 0.2; with one, its few
    updates raise it nearly to par. Once the values are final the bonus is gone."""
    ql = ObjectQLearning(QConfig(alpha_hold_updates=1000, initial_q=0.0, count_bonus=bonus),
                         {"dock": 1}, {"dock": 2})
    s = {"dock": 0}
    ql.visits["dock"][0] = [24, 1]
    ql.q["dock"][0] = [0.0, -0.2]

    def share_of_the_unlucky_one() -> float:
        rng = np.random.default_rng(0)
        return sum(ql.choose(s, rng)[1] == 1 for _ in range(4000)) / 4000

    raised = bonus / np.sqrt(2) - bonus / np.sqrt(25)
    expected = np.exp((-0.2 + raised) / 0.2)
    assert share_of_the_unlucky_one() == pytest.approx(expected / (1 + expected), abs=0.03)
    ql.update("dock", 1, s, s, -0.2)
    assert ql.visits["dock"][0].tolist() == [24, 2]   # every update is counted
    ql.config = QConfig(alpha_hold_updates=0, alpha_min=0.9, count_bonus=bonus)   # alpha at its minimum
    ql.q["dock"][0] = [0.0, -0.2]
    assert ql.exploiting
    assert share_of_the_unlucky_one() == pytest.approx(np.exp(-1) / (1 + np.exp(-1)), abs=0.03)


def test_the_exploitation_phase_draws_with_its_own_count_bonus():
    """Learning in the exploitation phase, the near-greedy draw is optimistic about the skill
    tried least: skill 1 (tried once, 0.02 below skill 0, tried 20 times) is drawn first with
    the bonus and almost never without it."""
    def draws_of_the_one_tried_least(bonus: float) -> float:
        ql = ObjectQLearning(QConfig(alpha_start=0.05, alpha_min=0.05, alpha_hold_updates=0, initial_q=0.0,
                                     count_bonus=0.5, exploitation_temperature=0.02, exploitation_learns=True,
                                     exploitation_count_bonus=bonus), {"dock": 1}, {"dock": 2})
        s = {"dock": 0}
        ql.update("dock", 0, s, s, 0.0)
        assert ql.exploiting
        ql.visits["dock"][0] = [20, 1]
        ql.q["dock"][0] = [0.0, -0.02]
        rng = np.random.default_rng(0)
        return sum(ql.choose(s, rng)[1] == 1 for _ in range(1000)) / 1000

    assert draws_of_the_one_tried_least(0.0) < 0.01          # count_bonus is the exploration's only
    assert draws_of_the_one_tried_least(0.1) > 0.99           # 0.1 / sqrt(2) - 0.1 / sqrt(21) > 0.02


@pytest.mark.parametrize("min_tries", [0, 2])
def test_a_state_whose_skills_were_tried_too_seldom_explores_on_while_the_others_exploit(min_tries):
    """Alpha is at its minimum. In state 0 every skill was tried often; in state 1 (energy,
    seldom visited) skill 1 (recharge) once, unluckily, 0.4 below skill 0 and 0.35 below
    skill 2. The near-greedy draw never tries it again; with exploitation_min_tries = 2 the
    draw in state 1 is among the skills tried fewer times, so skill 1 gets its second run
    (not skill 2, merely less bad), after which state 1 exploits too. State 0 exploits all
    along."""
    ql = ObjectQLearning(QConfig(alpha_start=0.05, alpha_min=0.05, alpha_hold_updates=0, initial_q=0.0,
                                 exploitation_temperature=0.02, exploitation_learns=True,
                                 exploitation_min_tries=min_tries), {"dock": 2}, {"dock": 3})
    ql.update("dock", 0, {"dock": 0}, {"dock": 0}, 0.0)
    assert ql.exploiting
    ql.visits["dock"][:] = [[20, 20, 20], [5, 1, 5]]
    ql.q["dock"][:] = [[0.0, -0.4, -0.05], [0.0, -0.4, -0.05]]
    rng = np.random.default_rng(0)

    def shares(state: int) -> list[float]:
        drawn = [ql.choose({"dock": state}, rng)[1] for _ in range(1000)]
        return [drawn.count(a) / 1000 for a in range(3)]

    assert shares(0)[0] > 0.99
    if min_tries:
        assert shares(1)[1] == 1.0
        ql.visits["dock"][1, 1] = 2          # its second run: the state exploits from now on
    assert shares(1)[0] > 0.99


@pytest.mark.parametrize("settings, match", [
    ({"exploitation_min_tries": -1}, "exploitation_min_tries"),
    ({"exploitation_min_tries": 2}, "exploitation_learns"),   # final values: exploring teaches nothing
])
def test_bad_exploitation_min_tries_are_refused(settings, match):
    with pytest.raises(ValueError, match=match):
        QConfig(**settings)


@pytest.mark.parametrize("value, match", [
    (-0.1, "exploitation_count_bonus"),
    (0.1, "exploitation_learns"),   # final values: nothing to explore for
])
def test_a_bad_exploitation_count_bonus_is_refused(value, match):
    with pytest.raises(ValueError, match=match):
        QConfig(exploitation_count_bonus=value)


def test_a_negative_count_bonus_is_refused():
    with pytest.raises(ValueError, match="count_bonus"):
        QConfig(count_bonus=-0.1)


def test_a_negative_exploitation_temperature_is_refused():
    with pytest.raises(ValueError, match="exploitation_temperature"):
        QConfig(exploitation_temperature=-0.1)


@pytest.mark.parametrize("average", [False, True])
def test_averaged_replay_counts_an_unlucky_run_as_one_among_its_kind(average):
    """Recharging paid 0 three times, then a search that never found the dock cost 0.1;
    resting costs 0.05 each time. Replayed one after the other at a high alpha, the recharge
    is worth about its last run (below resting); averaged, about the mean of its runs."""
    ql = ObjectQLearning(QConfig(gamma=0.0, alpha_start=0.9, alpha_hold_updates=100, initial_q=0.0,
                                 replay_sweeps=10, replay_average=average), {"dock": 1}, {"dock": 2})
    s = {"dock": 0}
    recharge, rest = 0, 1
    for reward in (0.0, 0.0, 0.0, -0.1):
        ql.update("dock", recharge, s, s, reward)
        ql.update("dock", rest, s, s, -0.05)
    if average:
        assert ql.q["dock"][0, recharge] == pytest.approx(-0.025, abs=1e-6)
        assert ql.q["dock"][0, recharge] > ql.q["dock"][0, rest]
    else:
        assert ql.q["dock"][0, recharge] < ql.q["dock"][0, rest]


def test_a_semi_markov_discount_replaces_gamma_for_one_update_and_its_replays():
    """A skill that ran two periods passes gamma squared: the next state's value counts
    that much, in the update and each time the transition is replayed."""
    ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=1.0, alpha_hold_updates=100, initial_q=0.0,
                                 replay_sweeps=3), {"ball": 2}, {"ball": 1})
    ql.q["ball"][1, 0] = -1.0                                # the next state's value
    assert ql.update("ball", 0, {"ball": 0}, {"ball": 1}, -0.1, discount=0.81) == pytest.approx(-0.1 - 0.81)
    assert ql.update("ball", 0, {"ball": 0}, {"ball": 1}, -0.1) == pytest.approx(-0.1 - 0.9)  # gamma again
    with pytest.raises(ValueError, match="discount"):
        ql.update("ball", 0, {"ball": 0}, {"ball": 1}, -0.1, discount=1.5)


@pytest.mark.parametrize("untried, preferred", [("initial", "untried"), ("tried_mean", "chase")])
def test_an_untried_skill_is_read_at_the_mean_of_the_tried_ones_with_untried_tried_mean(untried, preferred):
    """Rewards below the initial 0 leave a skill never tried in a state at the top of it:
    greedy on nothing learned. Read at the mean of the tried values, it is neither the best
    nor the worst, and the tried skill that lost least is the greedy choice."""
    ql = ObjectQLearning(QConfig(gamma=0.9, alpha_start=0.9, alpha_decay=1.0, initial_q=0.0, untried=untried),
                         {"ball": 1}, {"ball": 3})
    chase, rest, never = 0, 1, 2
    s = {"ball": 0}
    ql.update("ball", chase, s, s, -0.02)
    ql.update("ball", rest, s, s, -0.08)
    assert ql.greedy(s) == ("ball", {"chase": chase, "untried": never}[preferred])
    q = ql.q["ball"][0]
    if untried == "tried_mean":
        assert ql.prior(s) == pytest.approx((q[chase] + q[rest]) / 2)
        assert ql.row("ball", s)[never] == pytest.approx(ql.prior(s)) and q[never] == 0.0   # read, not written
    else:
        assert ql.row("ball", s)[never] == 0.0


def test_the_value_of_a_state_reads_untried_skills_at_the_prior():
    """V (max over the next state's actions) sees the untried action at the tried mean, not at
    the initial 0: a transition into a state whose tried skills all lose is worth their loss."""
    c = QConfig(gamma=1.0, alpha_start=1.0, alpha_decay=1.0, initial_q=0.0, untried="tried_mean")
    ql = ObjectQLearning(c, {"ball": 2}, {"ball": 2})
    a, b = {"ball": 0}, {"ball": 1}
    ql.update("ball", 0, b, b, -0.5)      # in b, action 0 loses 0.5 (alpha 1: Q = -0.5 + V(b) = -0.5 + 0)
    assert ql.q["ball"][1, 0] == pytest.approx(-0.5)
    ql.update("ball", 0, a, b, 0.0)       # into b: V(b) is -0.5 (action 1 read at the mean), not 0
    assert ql.q["ball"][0, 0] == pytest.approx(-0.5)
    # untried_in_value = false: V keeps the initial value, the greedy read still the prior.
    c = QConfig(gamma=1.0, alpha_start=1.0, alpha_decay=1.0, initial_q=0.0, untried="tried_mean", untried_in_value=False)
    ql = ObjectQLearning(c, {"ball": 2}, {"ball": 2})
    ql.update("ball", 0, b, b, -0.5)
    ql.update("ball", 0, a, b, 0.0)
    assert ql.q["ball"][0, 0] == pytest.approx(0.0) and ql.greedy(b) == ("ball", 0)


def test_an_unknown_untried_rule_is_a_config_error():
    with pytest.raises(ValueError, match="untried: expected one of 'initial', 'tried_mean'"):
        QConfig(untried="optimistic")
