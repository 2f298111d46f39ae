"""Env steps per second through Python: one `CrowdNavEnv`, and a `CrowdNavVectorEnv` of N envs,
no prediction, next to `crowdnav bench env` (the same simulator driven from Rust) when the
binary is there. Prints one JSON document.

    python python/bench.py [--steps 200000] [--envs 16] [--threads 1] [--rust target/release/crowdnav] [--inferred-steps 4800]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time

import sys

import numpy as np

# `python python/bench.py` puts python/ first on sys.path, where crowdnav_py/ is the source tree
# without the compiled extension: import the installed package instead.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _here]

from crowdnav_py import CrowdNavEnv, CrowdNavVectorEnv  # noqa: E402


def goal_seek_batch(robot_node: np.ndarray, fraction: float = 0.8) -> np.ndarray:
    """The Rust GoalSeek planner on a batch of robot_node rows (numpy, float64)."""
    px, py, gx, gy, theta = (robot_node[:, i].astype(np.float64) for i in (0, 1, 3, 4, 6))
    turn = (np.arctan2(gy - py, gx - px) - theta + np.pi) % (2 * np.pi) - np.pi
    a = np.empty((robot_node.shape[0], 2), np.float32)
    a[:, 0] = fraction
    a[:, 1] = np.clip(turn / 0.1, -1.0, 1.0)
    return a


def measure(fn, steps: int) -> dict:
    t0 = time.perf_counter()
    done = fn()
    secs = time.perf_counter() - t0
    return {"steps": done, "seconds": round(secs, 4), "steps_per_s": round(done / secs, 1)}


def single_env(steps: int, driver: str) -> dict:
    env = CrowdNavEnv(split="train")
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 2)).astype(np.float32)
    obs, _ = env.reset(seed=0)

    def run() -> int:
        nonlocal obs
        for t in range(steps):
            a = actions[t] if driver == "random" else goal_seek_batch(obs["robot_node"][None])[0]
            obs, _, te, tr, _ = env.step(a)
            if te or tr:
                obs, _ = env.reset()
        return steps

    return dict(measure(run, steps), envs=1, driver=driver)


def vector_env(steps: int, n: int, threads: int, copy: bool, driver: str, **kwargs) -> dict:
    venv = CrowdNavVectorEnv(n, threads=threads, copy=copy, split="train", **kwargs)
    rounds = -(-steps // n)
    actions = np.random.default_rng(0).uniform(-1, 1, (rounds, n, 2)).astype(np.float32)
    obs, _ = venv.reset(seed=0)

    def run() -> int:
        nonlocal obs
        for t in range(rounds):
            a = actions[t] if driver == "random" else goal_seek_batch(obs["robot_node"])
            obs = venv.step(a)[0]
        return rounds * n

    return dict(measure(run, steps), envs=n, threads=threads, copy=copy, driver=driver, **kwargs)


def rust_bench(binary: str, steps: int, n: int, threads: int) -> dict | None:
    if not os.path.exists(binary):
        return None
    cmd = [binary, "bench", "env", "--threads", str(threads), "--envs", str(n), "--steps", str(steps), "--format", "json"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return {"command": " ".join(cmd), "report": json.loads(out)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rust", default="target/release/crowdnav", help="crowdnav binary for the Rust figure ('' to skip)")
    p.add_argument("--inferred-steps", type=int, default=0, help="also time the vector env with the UAW-PCG predictor (42 features)")
    a = p.parse_args()
    report = {
        "benchmark": "crowdnav-py env steps/s (prediction none, train split)",
        "python": platform.python_version(),
        "machine": {"cpus": os.cpu_count(), "load_average_1m": round(os.getloadavg()[0], 2)},
        "single_env": [single_env(a.steps // 4, d) for d in ("random", "goal-seek")],
        "vec_env": [vector_env(a.steps, a.envs, a.threads, c, d) for d in ("random", "goal-seek") for c in (True, False)],
    }
    if a.inferred_steps:
        report["vec_env_inferred"] = vector_env(a.inferred_steps, a.envs, a.threads, True, "random", predictor="crowdnav-uaw-pcg")
    if a.rust:
        report["rust"] = rust_bench(a.rust, a.steps, a.envs, a.threads)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
