#!/usr/bin/env python3
"""How the DRL seed-runs fail: the figures of docs/results.md's "How the runs fail" paragraph.

Reads only committed results (results/<experiment>/<run>/seed-<s>/{test.json, test_episodes.csv});
standard library only:

    python3 experiments/failure_modes.py [--early-steps 10] [--rushing 6] [--start-speed BIN]

A run *rushes* when at least --rushing of its test episodes end in a collision within the first
--early-steps steps. Prints one line per seed-run, then the counts per group, Fisher's exact test
of the prediction runs with r_pred against those without, and the Pearson correlation of test
success with the mean nav time of the successful test episodes.

With --start-speed BIN (a `crowdnav` binary, `CROWDNAV_DATA_DIR` set), it also evaluates each
run's chosen policy on the validation split, never test, and compares the mean speed over the
episodes' first 10 steps (`start_speed_mps`) of the rushing runs with the others': a rushing run
never learned to slow down at its start.
"""

import argparse
import csv
import json
import math
import subprocess
from pathlib import Path

EXPERIMENTS = ["table3", "prediction_reward", "table5", "budget", "collision_penalty", "danger_penalty", "mirrored_scenarios", "discount", "saturation", "start_heading"]


def group(experiment: str, run: str) -> str:
    if experiment == "budget":
        if run.startswith("drl-uaw-pcg-l2-"):
            return "pre-tanh penalty, 2 M in 1 M's updates, prediction, r_pred"
        if run.endswith("-batch2x"):
            return "2 M in 1 M's updates, prediction, no r_pred"
        return f"2 M, {'no prediction' if run.startswith('drl-no-pred') else 'prediction, no r_pred'}"
    if experiment == "danger_penalty":
        return "speed-dependent danger penalty, prediction, no r_pred"
    if experiment == "mirrored_scenarios":
        return "mirrored training scenarios, prediction, no r_pred"
    if experiment == "discount":
        return "discount 0.995, prediction, no r_pred"
    if experiment == "saturation":
        if run.startswith("drl-no-pred"):
            return "pre-tanh penalty, no prediction"
        return f"pre-tanh penalty, prediction, {'no r_pred' if '-no-rpred' in run else 'r_pred'}"
    if experiment == "start_heading":
        if "-2m-batch2x" in run:
            return "pre-tanh penalty and turned starts, 2 M in 1 M's updates, prediction, r_pred"
        if run.endswith("-spin50"):
            return "pre-tanh penalty and turned starts, spin penalty 50, prediction, r_pred"
        return "pre-tanh penalty and turned starts, prediction, r_pred"
    if experiment == "collision_penalty":
        return f"collision -40, {'no r_pred' if '-no-rpred' in run else 'r_pred'}"
    if run.startswith("drl-no-pred"):
        return "no prediction"
    if experiment == "table5":
        if run.startswith("drl-uaw-pcg-l2-"):
            return f"pre-tanh penalty, Table V {run.removeprefix('drl-uaw-pcg-l2-')}"
        return f"Table V {run.removeprefix('drl-uaw-pcg-')}"
    if run.endswith("-no-rpred"):
        return "prediction, no r_pred"
    if run.endswith("-rpred-tenth"):
        return "prediction, r_pred x 0.1"
    if run.endswith("-rpred-warmup"):
        return "prediction, r_pred from update 200"
    return "prediction, r_pred"


def fisher_two_sided(a: int, b: int, c: int, d: int) -> float:
    """Fisher's exact test of the 2x2 table [[a, b], [c, d]], two-sided."""
    n, row, col = a + b + c + d, a + b, a + c

    def p(x: int) -> float:
        return math.comb(row, x) * math.comb(n - row, col - x) / math.comb(n, col)

    observed = p(a)
    return sum(p(x) for x in range(max(0, col - (n - row)), min(row, col) + 1) if p(x) <= observed * (1 + 1e-9))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--early-steps", type=int, default=10)
    ap.add_argument("--rushing", type=int, default=6)
    ap.add_argument("--start-speed", metavar="BIN", help="a crowdnav binary: also compare the chosen policies' validation start speeds")
    args = ap.parse_args()

    runs = []
    for experiment in EXPERIMENTS:
        for test in sorted((args.results / experiment).glob("drl-*/seed-*/test.json")):
            seed_dir = test.parent
            rows = list(csv.DictReader(open(seed_dir / "test_episodes.csv")))
            collided = [r for r in rows if r["outcome"] == "collision"]
            early = [r for r in collided if int(r["steps"]) <= args.early_steps]
            speeds = [float(r["speed_at_min_intrusion_mps"]) for r in early if r["speed_at_min_intrusion_mps"]]
            success = [r for r in rows if r["outcome"] == "success"]
            runs.append(
                {
                    "experiment": experiment,
                    "run": seed_dir.parent.name,
                    "seed": json.loads(test.read_text())["seed"],
                    "group": group(experiment, seed_dir.parent.name),
                    "success": len(success) / len(rows),
                    "nav_time_s": sum(float(r["nav_time_s"]) for r in success) / len(success) if success else math.nan,
                    "early": len(early),
                    "timeouts": sum(r["outcome"] == "timeout" for r in rows),
                    "speeds": speeds,
                    "collision_speeds": [float(r["speed_at_min_intrusion_mps"]) for r in collided if r["speed_at_min_intrusion_mps"]],
                    "collisions": len(collided),
                    "rushing": len(early) >= args.rushing,
                    "failed": {int(r["scenario"]): r["outcome"] for r in rows if r["outcome"] != "success"},
                    "policy": seed_dir / "policy",
                }
            )
    for r in runs:
        print(
            f"{r['experiment']:18} {r['run']:28} seed {r['seed']}  test success {r['success']:.3f}  "
            f"nav time {r['nav_time_s']:5.2f} s  collisions within {args.early_steps} steps {r['early']:2}  time-outs {r['timeouts']:2}"
            f"{'  rushing' if r['rushing'] else ''}"
        )
    print()
    groups = {}
    for r in runs:
        groups.setdefault(r["group"], []).append(r)
    for name, rs in groups.items():
        print(f"{name:28} rushing {sum(r['rushing'] for r in rs)} of {len(rs)}")
    rushing = [r for r in runs if r["rushing"]]
    other = [r for r in runs if not r["rushing"]]
    speeds = sorted(s for r in rushing for s in r["speeds"])
    print(f"\n{len(runs)} seed-runs; rushing {len(rushing)}: test success {min(r['success'] for r in rushing):.3f}-"
          f"{max(r['success'] for r in rushing):.3f}; the others {min(r['success'] for r in other):.3f}-{max(r['success'] for r in other):.3f}")
    if speeds:
        print(f"the rushing runs' early collisions: {sum(r['early'] for r in rushing)}, {len(speeds)} with an intrusion speed, "
              f"{sum(s > 3.5 for s in speeds)} above 3.5 m/s, median {speeds[len(speeds) // 2]:.2f} m/s")
    with_r = groups.get("prediction, r_pred", [])
    without = groups.get("prediction, no r_pred", [])
    a, c = sum(r["rushing"] for r in with_r), sum(r["rushing"] for r in without)
    print(f"prediction with r_pred {a}/{len(with_r)} against without {c}/{len(without)}: "
          f"Fisher's exact test p = {fisher_two_sided(a, len(with_r) - a, c, len(without) - c):.4f}")
    # The authors' UAW-PCG at the paper's collision penalty against the same run at -40.
    for base_run, dear_run in [("drl-uaw-pcg", "drl-uaw-pcg-col40"), ("drl-uaw-pcg-no-rpred", "drl-uaw-pcg-no-rpred-col40")]:
        base = [r for r in runs if r["run"] == base_run and r["experiment"] != "collision_penalty"]
        dear = [r for r in runs if r["run"] == dear_run]
        if dear:
            a, c = sum(r["rushing"] for r in base), sum(r["rushing"] for r in dear)
            print(f"{base_run}: collision -20 rushing {a}/{len(base)} against -40 {c}/{len(dear)}: "
                  f"Fisher's exact test p = {fisher_two_sided(a, len(base) - a, c, len(dear) - c):.4f}")
    # Where the other runs fail: a few scenes hold most of their collisions and time-outs.
    failures = {}
    for r in other:
        for scenario, outcome in r["failed"].items():
            failures.setdefault(scenario, []).append(outcome)
    ranked = sorted(failures.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    total = sum(len(v) for v in failures.values())
    print(f"the {len(other)} other seed-runs' {total} test failures by scenario (failed runs: collisions + time-outs): "
          + ", ".join(f"{k} {len(v)} ({v.count('collision')} + {v.count('timeout')})" for k, v in ranked[:8]))
    # Whether the waiting runs' collisions could be avoided: the AV's speed at the episode's closest
    # intrusion; near zero would be a pedestrian walking into an AV that had already stopped.
    waiting = sorted(v for r in other for v in r["collision_speeds"])
    if waiting:
        print(f"the other seed-runs' {sum(r['collisions'] for r in other)} collisions: {len(waiting)} with an intrusion speed, "
              f"median {waiting[len(waiting) // 2]:.2f} m/s, {sum(v < 0.5 for v in waiting)} below 0.5 m/s")
    # A run without a successful episode has no nav time and stays out of the correlation.
    timed = [r for r in runs if not math.isnan(r["nav_time_s"])]
    xs, ys = [r["nav_time_s"] for r in timed], [r["success"] for r in timed]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    cov = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    pearson = cov / math.sqrt(sum((x - mx) ** 2 for x in xs) * sum((y - my) ** 2 for y in ys))
    print(f"Pearson r of test success and mean nav time over {len(timed)} seed-runs: {pearson:.3f}")
    if args.start_speed:
        start_speeds(runs, args.start_speed)


def start_speeds(runs: list, binary: str) -> None:
    """The chosen policies' mean speed over the first 10 steps of the validation episodes."""
    for r in runs:
        out = subprocess.run([binary, "eval", "--planner", "policy", "--checkpoint", str(r["policy"]), "--split", "validation", "--format", "json"],
                             capture_output=True, text=True, check=True).stdout
        r["start_speed"] = json.loads(out)["start_speed_mps"]["mean"]
    rushing = sorted(r["start_speed"] for r in runs if r["rushing"])
    other = sorted(r["start_speed"] for r in runs if not r["rushing"])
    print(f"validation start speed (m/s): rushing {rushing[0]:.2f}-{rushing[-1]:.2f}, median {rushing[len(rushing) // 2]:.2f}; "
          f"the others {other[0]:.2f}-{other[-1]:.2f}, median {other[len(other) // 2]:.2f}")
    for threshold in (3.9, 4.0):
        print(f"at or above {threshold} m/s: {sum(v >= threshold for v in rushing)} of {len(rushing)} rushing runs, "
              f"{sum(v >= threshold for v in other)} of {len(other)} others")


if __name__ == "__main__":
    main()
