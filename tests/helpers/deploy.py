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
