#!/usr/bin/env python3
"""The Welch's t-tests behind the "paper's four claims" of docs/results.md and the README, from committed results only.

Each comparison takes one test-split rate per seed (results/<experiment>/<run>/seed-<s>/test.json,
every seed that has one) and tests the difference of the seed means; standard library only:

    python3 experiments/claims.py

Prints, per comparison: mean ± sample std and the seed count of each side, Welch's t, its
Welch–Satterthwaite degrees of freedom, the two-sided p-value and the 95 % confidence interval of
the difference; where the paper's Table III gives the same difference, whether it lies inside that
interval (outside: the paper's size is refuted, whatever the direction). Then the one-sample tests
of DRL rows against an MPC row (one deterministic evaluation, so a fixed number) and the paired
t-test of the speed-dependent penalty on the seeds both No-pred rows share, and the F-tests of the seed
spreads in SPREADS.
"""

import json
import math
import statistics as st
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "results"

# Table III of the paper: (success, collision, time-out) per row.
PAPER = {
    "no-pred": (0.84, 0.07, 0.09),
    "no-pred-sd": (0.90, 0.02, 0.09),
    "pcg": (0.90, 0.05, 0.05),
    "uaw-pcg": (0.95, 0.03, 0.02),
    "gt": (0.95, 0.02, 0.03),
    "mpc-ed-soft": (0.84, 0.07, 0.09),
}
RATES = ("success_rate", "collision_rate", "timeout_rate")

# The paper's row behind each run trained with the paper's reward (the penalised `-l2` runs add only our
# loss term); runs without `r_pred` have no row there.
PAPER_ROW = {
    "drl-no-pred": "no-pred",
    "drl-no-pred-l2": "no-pred",
    "drl-no-pred-sd": "no-pred-sd",
    "drl-pcg": "pcg",
    "drl-pcg-l2": "pcg",
    "drl-uaw-pcg": "uaw-pcg",
    "drl-uaw-pcg-l2": "uaw-pcg",
    "drl-gt": "gt",
    "drl-gt-l2": "gt",
    "mpc-ed-soft": "mpc-ed-soft",
}

# (label, (experiment, run), (experiment, run), rate)
COMPARISONS = [
    ("1: No pred vs PCG (paper's reward)", ("table3", "drl-no-pred"), ("table3", "drl-pcg"), "success_rate"),
    ("1: GT without r_pred vs No pred", ("prediction_reward", "drl-gt-no-rpred"), ("table3", "drl-no-pred"), "success_rate"),
    ("1: collisions, No pred vs GT without r_pred", ("table3", "drl-no-pred"), ("prediction_reward", "drl-gt-no-rpred"), "collision_rate"),
    ("1: UAW-PCG without r_pred vs No pred", ("prediction_reward", "drl-uaw-pcg-no-rpred"), ("table3", "drl-no-pred"), "success_rate"),
    ("2: UAW-PCG vs PCG, both without r_pred", ("prediction_reward", "drl-uaw-pcg-no-rpred"), ("prediction_reward", "drl-pcg-no-rpred"), "success_rate"),
    ("3: collisions, No pred vs No pred SD", ("table3", "drl-no-pred"), ("table3", "drl-no-pred-sd"), "collision_rate"),
    ("discount 0.995 vs 0.99, without r_pred", ("discount", "drl-uaw-pcg-no-rpred-gamma995"), ("prediction_reward", "drl-uaw-pcg-no-rpred"), "success_rate"),
    ("pre-tanh penalty vs none, UAW-PCG with r_pred", ("saturation", "drl-uaw-pcg-l2"), ("table3", "drl-uaw-pcg"), "success_rate"),
    ("collisions, UAW-PCG with r_pred: none vs penalty", ("table3", "drl-uaw-pcg"), ("saturation", "drl-uaw-pcg-l2"), "collision_rate"),
    ("1: UAW-PCG with r_pred and penalty vs No pred", ("saturation", "drl-uaw-pcg-l2"), ("table3", "drl-no-pred"), "success_rate"),
    ("1: with the penalty, UAW-PCG vs No pred", ("saturation", "drl-uaw-pcg-l2"), ("saturation", "drl-no-pred-l2"), "success_rate"),
    ("1: with the penalty, PCG vs No pred", ("saturation", "drl-pcg-l2"), ("saturation", "drl-no-pred-l2"), "success_rate"),
    ("2: with the penalty, UAW-PCG vs PCG", ("saturation", "drl-uaw-pcg-l2"), ("saturation", "drl-pcg-l2"), "success_rate"),
    ("1: with the penalty, GT vs No pred", ("saturation", "drl-gt-l2"), ("saturation", "drl-no-pred-l2"), "success_rate"),
    ("1: with the penalty, UAW-PCG vs GT", ("saturation", "drl-uaw-pcg-l2"), ("saturation", "drl-gt-l2"), "success_rate"),
    ("time-outs, with the penalty, GT vs UAW-PCG", ("saturation", "drl-gt-l2"), ("saturation", "drl-uaw-pcg-l2"), "timeout_rate"),
    ("1: collisions, with the penalty, No pred vs UAW-PCG", ("saturation", "drl-no-pred-l2"), ("saturation", "drl-uaw-pcg-l2"), "collision_rate"),
    ("2: collisions, with the penalty, PCG vs UAW-PCG", ("saturation", "drl-pcg-l2"), ("saturation", "drl-uaw-pcg-l2"), "collision_rate"),
    ("penalty vs none, No pred", ("saturation", "drl-no-pred-l2"), ("table3", "drl-no-pred"), "success_rate"),
    ("turned starts vs none, UAW-PCG with penalty", ("start_heading", "drl-uaw-pcg-l2-turned"), ("saturation", "drl-uaw-pcg-l2"), "success_rate"),
    ("time-outs, UAW-PCG+penalty: none vs turned", ("saturation", "drl-uaw-pcg-l2"), ("start_heading", "drl-uaw-pcg-l2-turned"), "timeout_rate"),
    ("2 M batch 2x vs 1 M, UAW-PCG with penalty", ("budget", "drl-uaw-pcg-l2-2m-batch2x"), ("saturation", "drl-uaw-pcg-l2"), "success_rate"),
    ("collisions, UAW-PCG+penalty: 1 M vs 2 M batch 2x", ("saturation", "drl-uaw-pcg-l2"), ("budget", "drl-uaw-pcg-l2-2m-batch2x"), "collision_rate"),
    ("turned starts: spin penalty 50 vs 200", ("start_heading", "drl-uaw-pcg-l2-turned-spin50"), ("start_heading", "drl-uaw-pcg-l2-turned"), "success_rate"),
    ("time-outs, turned starts: spin 200 vs 50", ("start_heading", "drl-uaw-pcg-l2-turned"), ("start_heading", "drl-uaw-pcg-l2-turned-spin50"), "timeout_rate"),
    ("collisions, turned starts: spin 200 vs 50", ("start_heading", "drl-uaw-pcg-l2-turned"), ("start_heading", "drl-uaw-pcg-l2-turned-spin50"), "collision_rate"),
    ("turned, spin 50 vs no turns, UAW-PCG+penalty", ("start_heading", "drl-uaw-pcg-l2-turned-spin50"), ("saturation", "drl-uaw-pcg-l2"), "success_rate"),
    ("Table V: r_g 100 vs 1", ("table5", "drl-uaw-pcg-rg100"), ("table5", "drl-uaw-pcg-rg1"), "success_rate"),
    ("Table V, with the penalty: r_g 100 vs 1", ("table5", "drl-uaw-pcg-l2-rg100"), ("table5", "drl-uaw-pcg-l2-rg1"), "success_rate"),
    ("Table V collisions, with the penalty: 100 vs 1", ("table5", "drl-uaw-pcg-l2-rg100"), ("table5", "drl-uaw-pcg-l2-rg1"), "collision_rate"),
    ("Table V time-outs, with the penalty: 1 vs 100", ("table5", "drl-uaw-pcg-l2-rg1"), ("table5", "drl-uaw-pcg-l2-rg100"), "timeout_rate"),
    ("Table V time-outs, with the penalty: 10 vs 100", ("saturation", "drl-uaw-pcg-l2"), ("table5", "drl-uaw-pcg-l2-rg100"), "timeout_rate"),
]

# (label, DRL (experiment, run), MPC (experiment, row), rate): the seed means against one number.
ONE_SAMPLE = [
    ("4: with the penalty, UAW-PCG vs MPC ED soft", ("saturation", "drl-uaw-pcg-l2"), ("table3", "mpc-ed-soft"), "success_rate"),
    ("4: collisions, UAW-PCG w/ penalty vs MPC ED soft", ("saturation", "drl-uaw-pcg-l2"), ("table3", "mpc-ed-soft"), "collision_rate"),
    ("4: UAW-PCG without r_pred vs MPC ED soft", ("prediction_reward", "drl-uaw-pcg-no-rpred"), ("table3", "mpc-ed-soft"), "success_rate"),
]


# The seed spread of two runs: the F-test of their variances (label, run, run, rate).
SPREADS = [
    ("spread, UAW-PCG+penalty: 1 M vs 2 M batch 2x", ("saturation", "drl-uaw-pcg-l2"), ("budget", "drl-uaw-pcg-l2-2m-batch2x"), "success_rate"),
]


def rates(experiment: str, run: str, rate: str) -> dict[int, float]:
    out = {}
    for f in sorted((RESULTS / experiment / run).glob("seed-*/test.json")):
        out[int(f.parent.name.removeprefix("seed-"))] = json.loads(f.read_text())["summary"][rate]
    return out


def betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularised incomplete beta function (Numerical Recipes)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        for aa in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)), -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 3e-14:
            break
    return h


def betai(a: float, b: float, x: float) -> float:
    if x <= 0.0 or x >= 1.0:
        return max(0.0, min(1.0, x))
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log(1.0 - x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * betacf(a, b, x) / a
    return 1.0 - front * betacf(b, a, 1.0 - x) / b


def p_two_sided(t: float, dof: float) -> float:
    return betai(dof / 2.0, 0.5, dof / (dof + t * t))


def t_critical(dof: float, p: float = 0.05) -> float:
    """The t beyond which the two-sided p-value falls under p (bisection; p_two_sided falls with t)."""
    lo, hi = 0.0, 1e3
    for _ in range(200):
        mid = (lo + hi) / 2.0
        lo, hi = (mid, hi) if p_two_sided(mid, dof) > p else (lo, mid)
    return (lo + hi) / 2.0


def welch(a: list[float], b: list[float]) -> tuple[float, float, float, float]:
    """Welch's t, its degrees of freedom, the two-sided p-value and the standard error of the difference."""
    va, vb = st.variance(a) / len(a), st.variance(b) / len(b)
    se = math.sqrt(va + vb)
    t = (st.mean(a) - st.mean(b)) / se
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return t, dof, p_two_sided(t, dof), se


def interval(diff: float, se: float, dof: float, paper: float | None) -> str:
    half = t_critical(dof) * se
    out = f"diff {diff:+.3f} [{diff - half:+.3f}, {diff + half:+.3f}]"
    if paper is not None:
        out += f"; paper {paper:+.3f} " + ("inside" if abs(paper - diff) <= half else "outside")
    return out


def paper_rate(run: str, rate: str) -> float | None:
    row = PAPER_ROW.get(run)
    return PAPER[row][RATES.index(rate)] if row else None


def paper_diff(x: tuple[str, str], y: tuple[str, str], rate: str) -> float | None:
    """The paper's difference, where its Table III has both sides as different rows."""
    if PAPER_ROW.get(x[1]) == PAPER_ROW.get(y[1]):
        return None
    a, b = paper_rate(x[1], rate), paper_rate(y[1], rate)
    return None if a is None or b is None else a - b


def side(v: dict[int, float]) -> str:
    return f"{st.mean(v.values()):.3f} ± {st.stdev(v.values()):.3f} ({len(v)})"


def main() -> None:
    for label, x, y, rate in COMPARISONS:
        a, b = rates(*x, rate), rates(*y, rate)
        t, dof, p, se = welch(list(a.values()), list(b.values()))
        diff = st.mean(a.values()) - st.mean(b.values())
        print(f"{label:45s} {rate:15s} {side(a)} vs {side(b)}: t = {t:.2f}, dof = {dof:.1f}, p = {p:.3f}; {interval(diff, se, dof, paper_diff(x, y, rate))}")
    for label, x, (experiment, row), rate in ONE_SAMPLE:
        a = list(rates(*x, rate).values())
        mpc = json.loads((RESULTS / experiment / row / "test.json").read_text())["summary"][rate]
        se, dof = st.stdev(a) / math.sqrt(len(a)), len(a) - 1
        t = (st.mean(a) - mpc) / se
        print(
            f"{label:45s} {rate:15s} {st.mean(a):.3f} ± {st.stdev(a):.3f} ({len(a)}) vs {mpc:.3f}: t = {t:.2f}, dof = {dof}, "
            f"p = {p_two_sided(t, dof):.3f}; {interval(st.mean(a) - mpc, se, dof, paper_diff(x, (experiment, row), rate))}"
        )
    for label, x, y, rate in SPREADS:
        a, b = list(rates(*x, rate).values()), list(rates(*y, rate).values())
        f, d1, d2 = st.variance(a) / st.variance(b), len(a) - 1, len(b) - 1
        below = betai(d1 / 2.0, d2 / 2.0, d1 * f / (d1 * f + d2))
        print(f"{label:45s} {rate:15s} variance ratio F = {f:.2f} ({d1}, {d2} dof), two-sided p = {2 * min(below, 1 - below):.3f}")
    nopred, sd = rates("table3", "drl-no-pred", "collision_rate"), rates("table3", "drl-no-pred-sd", "collision_rate")
    shared = sorted(set(nopred) & set(sd))
    d = [nopred[s] - sd[s] for s in shared]
    t = st.mean(d) / (st.stdev(d) / math.sqrt(len(d)))
    print(f"3: collisions, No pred - No pred SD, paired on seeds {shared[0]}-{shared[-1]}: t = {t:.2f}, dof = {len(d) - 1}, p = {p_two_sided(t, len(d) - 1):.3f}")


if __name__ == "__main__":
    main()
