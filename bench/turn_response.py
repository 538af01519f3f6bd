"""Turn response: how much of what a turn command does to the body's heading the command
explains, and how much the command of the iteration before adds.

The simulated AIBO's gait closes a PI loop on its gyro, so a turn carries over into the
next iteration. Each episode drives the robot (World in DIRECT mode, the default world)
with random turn commands, one per iteration, and records the change of heading per
iteration; a least-squares fit of that change on the command, then on the command and the
previous one, gives the residual each leaves (what a world model reading only the
current turn must take as noise). Beside it, the perception's bearing error against the
ground truth, so that the two noises can be compared.

    python bench/turn_response.py [--quick] [--episodes N] [--iterations N] [--json PATH]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from benchlib import write_json

COMMANDS = (-0.25, -0.125, 0.0, 0.125, 0.25)   # rad/s: the AIBO's actuator range, in steps


def drive(episodes: int, iterations: int, seed: int) -> np.ndarray:
    """Rows (command, previous command, heading change, perceived bearing, true bearing,
    true distance, event) per iteration; event = 1 where the teacher moved the ball or the
    robot (the heading change or the bearing is then not the turn's)."""
    from mdb.config import resolve_path
    from mdb.robot_config import load_robot
    from services.robot_gateway.perception import Camera, perceive
    from sim.world import World, WorldConfig

    robot = load_robot(resolve_path("deploy/robots/aibo.toml"))
    camera = Camera(robot.camera)
    rng = np.random.default_rng(seed)
    rows = []
    with World(WorldConfig()) as world:
        for episode in range(episodes):
            world.reset(seed=seed + episode, placement=(1.5, 0.0))
            previous, yaw = 0.0, world.truth.robot_yaw
            for _ in range(iterations):
                command = float(rng.choice(COMMANDS))
                frame = world.step({"angular_speed": command})
                # The frame is what the robot sensed before the teacher's turn; the truth
                # after it, so compare on iterations without a teacher's event only.
                event = any(e.kind in ("catch", "lost", "ball_placed", "robot_moved") for e in world.events
                            if e.iteration == world.seq)
                image = np.frombuffer(frame.image, np.uint8).reshape(frame.height, frame.width, 3)
                ball = perceive(image, camera, robot.targets, frame.sensors)["ball"]
                now = world.truth.robot_yaw
                turn = (now - yaw + math.pi) % (2 * math.pi) - math.pi
                rows.append((command, previous, turn, ball.angle if ball.visible else math.nan,
                             world.truth.ball_bearing, world.truth.ball_distance, float(event)))
                previous, yaw = command, now
    return np.array(rows)


def analyse(rows: np.ndarray) -> dict:
    command, previous, turn, perceived, bearing, distance, event = rows.T
    calm = event == 0
    out: dict = {"iterations": int(len(rows)), "iterations_without_teacher": int(calm.sum())}
    per_command = {}
    for c in COMMANDS:
        m = calm & (command == c)
        if m.any():
            per_command[f"{c:+.3f}"] = {"n": int(m.sum()), "heading_change_mean_rad": float(turn[m].mean()),
                                        "heading_change_sd_rad": float(turn[m].std())}
    out["per_command"] = per_command
    for name, columns in (("command", [command]), ("command_and_previous", [command, previous])):
        x = np.column_stack([*columns, np.ones_like(command)])[calm]
        coef, *_ = np.linalg.lstsq(x, turn[calm], rcond=None)
        residual = turn[calm] - x @ coef
        out[f"residual_sd_rad_{name}"] = float(residual.std())
        out[f"coefficients_s_{name}"] = [float(v) for v in coef[:-1]]
    out["variance_explained_by_previous_fraction"] = 1.0 - (out["residual_sd_rad_command_and_previous"] /
                                                   out["residual_sd_rad_command"]) ** 2
    seen = calm & ~np.isnan(perceived) & (distance > 1.0)
    out["bearing_error_sd_rad_beyond_1m"] = float((perceived[seen] - bearing[seen]).std()) if seen.any() else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 episodes of 40 iterations (seconds)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes (default 8; --quick 2)")
    ap.add_argument("--iterations", type=int, default=40, help="iterations per episode (default 40)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="PATH")
    ns = ap.parse_args()
    episodes = ns.episodes or (2 if ns.quick else 8)
    t0 = time.perf_counter()
    result = {"episodes": episodes, "iterations_per_episode": ns.iterations, "seed": ns.seed,
              **analyse(drive(episodes, ns.iterations, ns.seed))}
    result["wall_s"] = time.perf_counter() - t0
    print(f"\nTurn response of the simulated AIBO: {episodes} episodes x {ns.iterations} random turn commands "
          f"({result['iterations_without_teacher']} iterations without a teacher's move)")
    print("command rad/s   n   heading change per iteration, mean +- sd (rad)")
    for c, r in result["per_command"].items():
        print(f"{c:>13} {r['n']:>4}   {r['heading_change_mean_rad']:+.3f} +- {r['heading_change_sd_rad']:.3f}")
    print(f"residual sd, fitted on the command:                  {result['residual_sd_rad_command']:.4f} rad")
    print(f"residual sd, fitted on the command and the previous: {result['residual_sd_rad_command_and_previous']:.4f} rad"
          f" (coefficients {', '.join(f'{v:.3f}' for v in result['coefficients_s_command_and_previous'])} s)")
    print(f"variance the previous command explains beyond the command: {result['variance_explained_by_previous_fraction']:.0%}")
    if result["bearing_error_sd_rad_beyond_1m"] is not None:
        print(f"perception's bearing error beyond 1 m, sd: {result['bearing_error_sd_rad_beyond_1m']:.4f} rad")
    print(f"({result['wall_s']:.1f} s)")
    if ns.json:
        write_json(ns.json, result)


if __name__ == "__main__":
    main()
