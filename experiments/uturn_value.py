#!/usr/bin/env python3
"""What the paper's reward pays for turning round: scripted drivers in the two test scenes that
start facing away from the goal (304, 307; docs/results.md, "What the waiting runs lose").

Each driver runs once per scene in the faithful simulator (crowdnav_py, the env of a committed
run's config: the authors' reward, UAW-PCG prediction with `r_pred`), and the script prints its
outcome and its return, undiscounted and discounted at the recipe's γ = 0.99 — what PPO
maximises. The drivers:

* `stand`: speed 0, no turn — time-out, return ≈ 0 (r_pred aside);
* `away <v>`: straight on at v m/s, the way the AV faces (what the waiting runs do);
* `turn <ρ> <v>`: turn towards the goal at ρ·0.1 rad a step at v m/s while the heading error
  exceeds 0.2 rad, then pursue the goal at v_max (steering ∝ heading error);
and each again in the scenes as `env.fixes.at_rest_heading_from_path` resets them (facing the way
the logged car leaves): the same drive without the turn, so the difference between the two is
what the U-turn costs. `--spin-penalty` replaces the authors' 200 of r_spin = −200·r².

    python/ci.sh          # once: builds crowdnav_py into target/crowdnav-py-venv
    CROWDNAV_DATA_DIR=... target/crowdnav-py-venv/bin/python experiments/uturn_value.py \
        [--config results/saturation/drl-uaw-pcg-l2/seed-1/config.toml] [--spin-penalty 50] [--format json]
"""

import argparse
import json
import math
import sys
import tomllib

import crowdnav_py

V_MAX = 15.0 / 3.6
GAMMA = 0.99


def wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def driver(kind, rho=1.0, v=0.0):
    def act(obs):
        px, py, _, gx, gy, _, theta = obs["robot_node"][:7]
        err = wrap(math.atan2(gy - py, gx - px) - theta)
        if kind == "stand":
            return [0.0, 0.0]
        if kind == "away":
            return [v / V_MAX, 0.0]
        if abs(err) > 0.2:
            return [v / V_MAX, math.copysign(rho, err)]
        return [1.0, max(-1.0, min(1.0, err / 0.1))]

    return act


DRIVERS = [("stand", driver("stand"))]
DRIVERS += [(f"away {v:g}", driver("away", v=v)) for v in (0.5, 1.5)]
DRIVERS += [(f"turn {rho:g} {v:g}", driver("turn", rho, v)) for rho in (1.0, 0.7, 0.5) for v in (0.0, 1.0, 2.0)]


def run(env, scene, act, spin_penalty):
    obs, _ = env.reset(options={"scenario": scene})
    total = disc = 0.0
    spin = 0.0
    k = 0
    while True:
        a = act(obs)
        obs, r, term, trunc, info = env.step(a)
        total += float(r)
        disc += GAMMA**k * float(r)
        spin += -spin_penalty * (0.1 * max(-1.0, min(1.0, a[1]))) ** 2
        k += 1
        if term or trunc:
            return {"event": info["event"], "steps": k, "return": total, "discounted": disc, "spin": float(spin)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="results/saturation/drl-uaw-pcg-l2/seed-1/config.toml")
    ap.add_argument("--format", choices=["table", "json"], default="table")
    ap.add_argument("--scenes", default="304,307")
    ap.add_argument("--spin-penalty", type=float, help="env.reward.spin_penalty instead of the config's (the authors' 200)")
    args = ap.parse_args()
    scenes = [int(s) for s in args.scenes.split(",")]
    with open(args.config, "rb") as f:
        config = tomllib.load(f)
    rows = []
    for fix in (False, True):
        env_table = json.loads(json.dumps(config["env"]))
        env_table.setdefault("fixes", {})["at_rest_heading_from_path"] = fix
        if args.spin_penalty is not None:
            env_table["reward"]["spin_penalty"] = args.spin_penalty
        env = crowdnav_py.CrowdNavEnv(
            config=env_table, split="test", predictor=config["run"]["predictor"], predictor_dropout="seeded"
        )
        for scene in scenes:
            for name, act in DRIVERS:
                r = run(env, scene, act, env_table["reward"]["spin_penalty"])
                rows.append({"scene": scene, "at_rest_fix": fix, "driver": name, **r})
    if args.format == "json":
        json.dump(rows, sys.stdout, indent=1)
        print()
        return
    print(f"{'scene':>5} {'fix':>3} {'driver':<12} {'event':<10} {'steps':>5} {'return':>8} {'γ=0.99':>8} {'spin':>8}")
    for r in rows:
        print(f"{r['scene']:>5} {'yes' if r['at_rest_fix'] else 'no':>3} {r['driver']:<12} {r['event']:<10} {r['steps']:>5} "
              f"{r['return']:>8.1f} {r['discounted']:>8.1f} {r['spin']:>8.1f}")
    print("\nPer scene, the driver with the highest discounted return, and the best one that reaches the goal:")
    for scene in scenes:
        for fix in (False, True):
            rs = [r for r in rows if r["scene"] == scene and r["at_rest_fix"] == fix]
            best = max(rs, key=lambda r: r["discounted"])
            goals = [r for r in rs if r["event"] == "success"]
            line = f"  {scene} {'at-rest fix' if fix else 'faithful   '}: best {best['driver']} ({best['event']}, {best['discounted']:.1f})"
            if goals:
                g = max(goals, key=lambda r: r["discounted"])
                line += f"; best to the goal {g['driver']} ({g['discounted']:.1f})"
            print(line)


if __name__ == "__main__":
    main()
