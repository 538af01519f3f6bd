"""Tiny deployment files for system tests, on free loopback ports."""

from __future__ import annotations

from pathlib import Path

from tests.helpers.bus import free_port


def tiny_deployment(tmp_path: Path, iterations: int = 20, rerun: str = "off", extra: str = "",
                    gateway_args: str = "", robot_restart: str = "on-failure") -> tuple[Path, int, int]:
    """A one-host deployment (router, gateway, sim robot); returns (file, router port, robot port)."""
    zport, rport = free_port(), free_port()
    path = tmp_path / "deploy.toml"
    path.write_text(f"""
name = "test"
robot = "aibo"
run_dir = "{tmp_path / 'runs'}"
rerun = "{rerun}"
stop_timeout_s = 10

[[hosts]]
name = "local"
router = true
listen = ["tcp/127.0.0.1:{zport}"]

[[process]]
name = "gateway"
command = ["run", "robot_gateway", "--port", "{rport}"{gateway_args}]
restart = "on-failure"

[[process]]
name = "robot"
command = ["sim", "--port", "{rport}", "--iterations", "{iterations}"]
restart = "{robot_restart}"
main = true
{extra}
""")
    return path, zport, rport


def paper_deployment(tmp_path: Path, iterations: int, zport: int | None = None,
                     experiment_edits: dict[str, str] | None = None, rerun: str = "off",
                     deployment: str = "deploy/paper.toml", processes: str = "") -> tuple[Path, int]:
    """``deployment`` (one of the paper experiment's: deploy/paper.toml, deploy/evolved.toml)
    for an isolated run: free ports, the run dir in ``tmp_path``, no Rerun, ``iterations``
    for the robot, and ``processes`` (more ``[[process]]`` tables) appended. Returns
    (deployment file, router port)."""
    from tests.helpers.bus import REPO

    zport, rport = zport or free_port(), free_port()
    experiment = (REPO / "deploy/experiments/paper.toml").read_text()
    edits = {"iterations = 300": f"iterations = {iterations}", "port = 7600": f"port = {rport}",
             **(experiment_edits or {})}
    for old, new in edits.items():
        experiment = experiment.replace(old, new)
    (tmp_path / "paper.toml").write_text(experiment)
    text = (REPO / deployment).read_text() + "\n" + processes
    for old, new in {'run_dir = "runs"': f'run_dir = "{tmp_path / "runs"}"', 'rerun = "file"': f'rerun = "{rerun}"',
                     "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{zport}",
                     "deploy/experiments/paper.toml": str(tmp_path / "paper.toml"),
                     '"--robot-config", "deploy/robots/aibo.toml"]':
                         f'"--robot-config", "deploy/robots/aibo.toml", "--port", "{rport}"]'}.items():
        text = text.replace(old, new)
    (tmp_path / "deploy.toml").write_text(text)
    return tmp_path / "deploy.toml", zport
