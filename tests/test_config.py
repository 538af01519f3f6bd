"""Configuration files: errors name the file, the key and the problem; flags override."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys

import pytest

from mdb import config as cfg
from mdb.logs import BurstLog
from tests.helpers.bus import REPO, child_env


class Island(cfg.Config):
    population: int = 20
    algorithm: str = "de"
    f: float = 0.5
    timeout_s: float = 1.0

    def __post_init__(self) -> None:
        cfg.check_range("population", self.population, 4, 10_000)
        cfg.check_range("f", self.f, 0.0, 2.0)
        cfg.check_range("timeout_s", self.timeout_s, 0.01)
        cfg.check_choice("algorithm", self.algorithm, ["de", "jade"])


class Experiment(cfg.Config):
    name: str
    seed: int = 0
    models: list[str] = []
    island: Island = Island()
    islands: list[Island] = []


def _write(tmp_path, text):
    path = tmp_path / "exp.toml"
    path.write_text(text)
    return path


def _error(tmp_path, text) -> str:
    path = _write(tmp_path, text)
    with pytest.raises(cfg.ConfigError) as err:
        cfg.load(path, Experiment)
    message = str(err.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    return message[len(str(path)) + 2:]


def test_valid_file(tmp_path):
    conf = cfg.load(_write(tmp_path, 'name = "x"\n[island]\npopulation = 40\n'), Experiment)
    assert conf.island.population == 40 and conf.island.algorithm == "de"


@pytest.mark.parametrize("text, expected", [
    ('name = "x"\nsed = 1\n', "key 'sed': unknown key"),
    ('name = "x"\n[island]\npopulaton = 3\n', "key 'island.populaton': unknown key"),
    ('seed = 1\n', "key 'name': required key is missing"),
    ('name = "x"\nseed = "one"\n', "key 'seed': expected int, got str"),
    ('name = "x"\n[island]\npopulation = 2\n', "key 'island.population': expected a value in [4, 10000], got 2"),
    ('name = "x"\n[island]\nalgorithm = "pso"\n', "key 'island.algorithm': expected one of 'de', 'jade', got 'pso'"),
    ('name = "x"\n[island]\nf = nan\n', "key 'island.f': expected a number, got nan"),
    ('name = "x"\n[island]\ntimeout_s = nan\n', "key 'island.timeout_s': expected a number, got nan"),
    ('name = "x"\n[island]\nf = inf\n', "key 'island.f': expected a value in [0.0, 2.0], got inf"),
    ('name = "x"\n[island]\ntimeout_s = -inf\n', "key 'island.timeout_s': expected a value in [0.01, inf]"),
    ('name = "x"\n[[islands]]\n[[islands]]\nalgorithm = "pso"\n', "key 'islands[1].algorithm': expected one of"),
])
def test_errors_name_key_and_problem(tmp_path, text, expected):
    assert _error(tmp_path, text).startswith(expected)


def test_not_toml_and_missing_file(tmp_path):
    assert _error(tmp_path, "name = \n").startswith("not valid TOML")
    with pytest.raises(cfg.ConfigError, match="nope.toml: file not found"):
        cfg.load(tmp_path / "nope.toml", Experiment)


def test_flags_override_file(tmp_path):
    parser = argparse.ArgumentParser()
    cfg.add_arguments(parser, Experiment)
    ns = parser.parse_args(["--seed", "7", "--models", "a", "--models", "b"])
    conf = cfg.from_args(ns, Experiment, _write(tmp_path, 'name = "x"\nseed = 1\n'))
    assert (conf.name, conf.seed, conf.models) == ("x", 7, ["a", "b"])


def test_bad_config_exits_nonzero_with_one_line(tmp_path):
    path = tmp_path / "relay.toml"
    path.write_text("[relay]\ngain = 'high'\n")
    out = subprocess.run([sys.executable, "-m", "mdb", "run", "tests.helpers.relay:SPEC",
                          "--config", str(path)], cwd=REPO, env=child_env(),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip() == f"error: {path} [relay]: key 'gain': expected float, got str"


def test_unknown_service_exits_nonzero():
    out = subprocess.run([sys.executable, "-m", "mdb", "run", "no_such_service"], cwd=REPO,
                         env=child_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "unknown service 'no_such_service'" in out.stderr


def test_burst_log_logs_first_then_a_summary(caplog):
    clock = [0.0]
    burst = BurstLog(logging.getLogger("t"), window_s=5.0, clock=lambda: clock[0])
    with caplog.at_level(logging.WARNING):
        for i in range(100):
            burst.event("k", f"bad {i}")
        clock[0] = 6.0
        burst.flush()
    assert [r.getMessage() for r in caplog.records] == [
        "bad 0", "99 more like this on k in the last 5 s; last: bad 99"]


def test_the_gateways_recording_settings_are_checked():
    from services.robot_gateway.service import GatewayConfig

    with pytest.raises(ValueError, match="trace_image_every"):
        GatewayConfig(trace_image_every=0)
    with pytest.raises(ValueError, match="trace_image_scale"):
        GatewayConfig(trace_image_scale=0)
    assert GatewayConfig(trace_image_every=5, trace_image_scale=2).trace_image_scale == 2


def test_the_behaviours_exploration_and_model_window_are_checked(tmp_path):
    from services.behavior.service import BehaviorConfig

    path = _write(tmp_path, '[behavior]\nexploration_mode = "curious"\n')
    with pytest.raises(cfg.ConfigError, match="key 'exploration_mode': expected one of 'random', 'novelty'"):
        cfg.load(path, BehaviorConfig, "behavior")
    with pytest.raises(ValueError, match="model_window"):
        BehaviorConfig(model_window=-1)
    conf = BehaviorConfig(exploration_mode="novelty", model_window=60)
    assert conf.exploration.mode == "novelty"
    path = _write(tmp_path, '[behavior]\nselection = "evolved"\nevolve_every = 0\n')
    with pytest.raises(cfg.ConfigError, match="evolve_every"):
        cfg.load(path, BehaviorConfig, "behavior")
    path = _write(tmp_path, '[behavior]\nevolve_every_s = 0.5\n')   # the old timer is gone: said so
    with pytest.raises(cfg.ConfigError, match="evolve_every_s"):
        cfg.load(path, BehaviorConfig, "behavior")


def test_the_division_is_one_table_shared_by_the_memory_and_the_behaviour(tmp_path):
    from mdb import service as svc

    shared = tmp_path / "exp.toml"
    shared.write_text('[division]\ntargets = ["ball"]\ninternal = false\n[memory]\n[behavior]\n')
    for name in ("memory", "behavior"):
        conf = svc.parse(svc.load_spec(name), ["--config", str(shared)], env={}).conf
        assert conf.division.targets == ["ball"] and conf.division.internal is False, name
    twice = tmp_path / "twice.toml"
    twice.write_text('[division]\ntargets = ["ball"]\n[memory]\n[memory.division]\ntargets = ["dock"]\n')
    with pytest.raises(cfg.ConfigError, match=r"'memory.division': the file's \[division\] table is shared"):
        svc.parse(svc.load_spec("memory"), ["--config", str(twice)], env={})


@pytest.mark.parametrize("division, match", [
    ('targets = ["cat"]', r"\[division\] targets: 'cat' is not a target"),
    ('[division.satisfaction_inputs_by_motivation]\nenergy = ["sonar"]',
     r"\[division\] satisfaction_inputs_by_motivation\['energy'\]: \['sonar'\] are not inputs"),
    ('satisfaction_even = ["ball_distance"]', r"\[division\] satisfaction_even: the range of 'ball_distance'"),
])
def test_a_division_the_robot_cannot_have_is_refused_before_the_bus_opens(tmp_path, division, match):
    """The memory and the behaviour divide the robot file's sensors before they connect: a
    bad [division] is a configuration error naming the file and the key, not a traceback."""
    from mdb import service as svc

    path = tmp_path / "exp.toml"
    path.write_text(f'[division]\n{division}\n[memory]\n[behavior]\n')
    for name in ("memory", "behavior"):
        with pytest.raises(cfg.ConfigError, match=f"exp.toml: {match}"):
            svc.parse(svc.load_spec(name), ["--config", str(path)], env={})


def test_a_clamped_satisfaction_input_the_model_does_not_read_is_refused_before_the_bus_opens(tmp_path):
    from mdb import service as svc

    path = tmp_path / "exp.toml"
    path.write_text('[division]\ntargets = ["ball"]\ninternal = false\n'
                    '[behavior]\nclamp_satisfaction = ["ball_distance", "sonar"]\n')
    with pytest.raises(cfg.ConfigError, match=r"exp.toml: clamp_satisfaction: \['sonar'\] are not inputs of the "
                                              r"satisfaction model \(it reads \['ball_distance', 'ball_angle'\]\)"):
        svc.parse(svc.load_spec("behavior"), ["--config", str(path)], env={})
    path.write_text('[division]\ntargets = ["ball"]\ninternal = false\n[behavior]\nclamp_satisfaction = ["ball_distance"]\n')
    assert svc.parse(svc.load_spec("behavior"), ["--config", str(path)], env={}).conf.clamp_satisfaction == ["ball_distance"]


def test_the_memorys_stm_strategy_and_huber_delta_are_checked(tmp_path):
    from services.memory.core import MemoryConfig

    path = _write(tmp_path, '[memory]\n[memory.stm]\nstrategy = "lru"\n')
    with pytest.raises(cfg.ConfigError, match="key 'stm.strategy': expected one of 'fifo', 'saliency', 'coverage', 'spread'"):
        cfg.load(path, MemoryConfig, "memory")
    path = _write(tmp_path, '[memory]\n[memory.stm]\nhuber_delta = -0.5\n')
    with pytest.raises(cfg.ConfigError, match="key 'stm.huber_delta': expected a value in"):
        cfg.load(path, MemoryConfig, "memory")
    conf = cfg.load(_write(tmp_path, '[memory]\n[memory.stm]\nstrategy = "coverage"\nhuber_delta = 0.05\n'),
                    MemoryConfig, "memory")
    assert (conf.stm.strategy, conf.stm.huber_delta) == ("coverage", 0.05)


def test_an_evolver_takes_its_models_own_island_and_checks_it(tmp_path):
    from services.evolver.service import EvolverConfig

    text = ('[evolver]\nmodel = "{model}"\n[evolver.island]\nhidden = [4]\n'
            '[evolver.island_models.s_satisfaction]\nhidden = [4]\nrefine_every = {every}\n')
    conf = cfg.load(_write(tmp_path, text.format(model="s_satisfaction", every=20)), EvolverConfig, "evolver")
    assert conf.model_island.refine_every == 20
    conf = cfg.load(_write(tmp_path, text.format(model="w_ball_angle", every=20)), EvolverConfig, "evolver")
    assert conf.model_island.refine_every == 0 and conf.model_island is conf.island
    with pytest.raises(cfg.ConfigError, match="refine_every"):
        cfg.load(_write(tmp_path, text.format(model="s_satisfaction", every=-1)), EvolverConfig, "evolver")


@pytest.mark.parametrize("line, message", [('pace = "fast"', "key 'pace': expected one of"),
                                           ("generations_per_version = 0", "key 'generations_per_version'"),
                                           ("threads = 0", "key 'threads'")])
def test_bad_evolver_settings_are_rejected_by_name(tmp_path, line, message):
    from services.evolver.service import EvolverConfig

    with pytest.raises(cfg.ConfigError, match=message):
        cfg.load(_write(tmp_path, f'[evolver]\nmodel = "w_ball_angle"\n{line}\n'), EvolverConfig, "evolver")


@pytest.mark.parametrize("name", ["previous_angular_speed", "ball_angle"])
def test_a_robot_sensor_named_like_a_value_the_gateway_derives_is_refused(tmp_path, name):
    from mdb.robot_config import RobotConfig

    text = (REPO / "deploy/robots/aibo.toml").read_text()
    path = _write(tmp_path, text + f'\n[[sensors]]\nname = "{name}"\nmin = -1.0\nmax = 1.0\n')
    with pytest.raises(cfg.ConfigError, match=rf"key 'sensors': \['{name}'\] are names the gateway gives"):
        cfg.load(path, RobotConfig)
