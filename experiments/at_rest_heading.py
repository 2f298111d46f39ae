#!/usr/bin/env python3
"""What the two test scenes that start facing away from the goal cost every trained policy.

In test scenes 304 and 307 the logged car stands still at reset, so the AV's heading (the data's
velocity direction, spec environment.md §6) is the jitter of its position: 141° and 178° away from
the goal. This script evaluates every committed policy (results/<experiment>/<run>/seed-<s>/policy)
on the test split once more, in its own training env with `--set
env.fixes.at_rest_heading_from_path=true` (the ego at rest faces the way it leaves), and compares
each episode with the committed `test_episodes.csv`. A diagnostic of the explanation, not a Table
III number: the fix changes the test scenes. Standard library only:

    CROWDNAV_DATA_DIR=... python3 experiments/at_rest_heading.py target/release/crowdnav [--out FILE]

With --out, the seed-runs already listed in FILE are read from it, not evaluated again (a seed's
committed policy and test episodes are final), so a rerun evaluates only the new ones. Prints one
line per seed-run (test success without and with the fix, the outcomes of 304 and 307,
and whether every other episode is unchanged), then the outcome counts of the two scenes and the
mean success per run.
"""

import argparse
import collections
import csv
import subprocess
import tempfile
from pathlib import Path

SCENES = ("304", "307")


def episodes(path: Path) -> dict[str, dict[str, str]]:
    with path.open() as f:
        return {r["scenario"]: r for r in csv.DictReader(f)}


def success(eps: dict[str, dict[str, str]]) -> float:
    return sum(r["outcome"] == "success" for r in eps.values()) / len(eps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("binary", help="a crowdnav binary (CROWDNAV_DATA_DIR set)")
    ap.add_argument("--results", type=Path, default=Path("results"))
    ap.add_argument("--out", type=Path, help="a TSV file of per-seed lines: those it lists are reused, then all are written to it")
    args = ap.parse_args()

    known = {}
    if args.out and args.out.exists():
        with args.out.open() as f:
            known = {line.split("\t", 1)[0]: line.rstrip("\n") for line in list(f)[1:] if line.strip()}
    lines, rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in sorted(args.results.glob("*/*/seed-*")):
            if not (seed / "policy").is_dir():
                continue
            run = "/".join(seed.parts[-3:-1])
            if str(seed) in known:
                line = known[str(seed)]
                _, old_success, new_success, *scenes, others_same = line.split("\t")
                outcomes = [s.split("->") for s in scenes]
                rows.append((run, float(old_success), float(new_success), [o for o, _ in outcomes], [n for _, n in outcomes], others_same == "True"))
                lines.append(line)
                continue
            fixed_csv = Path(tmp) / "episodes.csv"
            cmd = [args.binary, "eval", "--planner", "policy", "--checkpoint", str(seed / "policy"), "--set", "env.fixes.at_rest_heading_from_path=true"]
            cmd += ["--split", "test", "--format", "json", "--episodes-csv", str(fixed_csv)]
            subprocess.run(cmd, check=True, capture_output=True)
            old, new = episodes(seed / "test_episodes.csv"), episodes(fixed_csv)
            others_same = all((new[k]["outcome"], new[k]["steps"]) == (old[k]["outcome"], old[k]["steps"]) for k in old if k not in SCENES)
            rows.append((run, success(old), success(new), [old[k]["outcome"] for k in SCENES], [new[k]["outcome"] for k in SCENES], others_same))
            line = f"{seed}\t{success(old):.3f}\t{success(new):.3f}\t" + "\t".join(f"{old[k]['outcome']}->{new[k]['outcome']}" for k in SCENES) + f"\t{others_same}"
            lines.append(line)
            print(line, flush=True)
    if args.out:
        header = "seed_run\ttest_success\tfixed_success\t" + "\t".join(f"scene_{k}" for k in SCENES) + "\tothers_unchanged\n"
        args.out.write_text(header + "\n".join(lines) + "\n")

    print(f"\n{len(rows)} seed-runs; every other episode unchanged in {sum(r[5] for r in rows)}")
    for i, k in enumerate(SCENES):
        print(f"scene {k}: data heading {dict(collections.Counter(r[3][i] for r in rows))}, with the fix {dict(collections.Counter(r[4][i] for r in rows))}")
    by_run = collections.defaultdict(list)
    for r in rows:
        by_run[r[0]].append(r)
    print("\nmean test success per run (seeds): data heading -> with the fix")
    for run, rs in by_run.items():
        print(f"  {run:55s} ({len(rs):2d}) {sum(r[1] for r in rs) / len(rs):.3f} -> {sum(r[2] for r in rs) / len(rs):.3f}")


if __name__ == "__main__":
    main()
