"""`evaluate`: the paper's evaluation protocol (every scenario of a split once, in order) with the
Rust metrics, from a Python policy or a built-in planner: one row of Table III."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from typing import Any, Union

import numpy as np

from . import _core
from ._common import config_error, make_spec

Policy = Union[str, Callable[[dict], Any]]


def evaluate(
    policy: Policy,
    split: str = "test",
    *,
    name: str | None = None,
    prediction: str | None = None,
    predictor: str | os.PathLike | None = None,
    predictor_dropout: str | None = None,
    predictor_seed: int = 0,
    danger_penalty: str | None = None,
    config: str | os.PathLike | Mapping | None = None,
    data_dir: str | os.PathLike | None = None,
    nav_time_full_steps: bool = False,
    per_episode_intrusion: bool = False,
    records: bool = False,
) -> dict[str, Any]:
    """Runs ``policy`` on every scenario of ``split`` and returns the summary (the Table III row).

    ``policy`` is a callable, observation dict (the env's observation) → action ``[speed
    fraction, heading-change fraction]``; if it has a ``reset()`` method, that is called before
    every episode (for recurrent policies). Or a planner name: ``"human-driver"`` (the logged ego
    driver, the paper's Human Driver row), ``"goal-seek"`` or ``"goal-seek:<speed fraction>"``.

    The env arguments are those of :func:`crowdnav_py.make_spec`. The result holds
    ``success_rate``, ``collision_rate``, ``timeout_rate``, ``nav_time_s``, ``path_length_m``,
    ``intrusion_ratio_pct``, ``intrusion_min_dist_m``, ``intrusion_speed_mps`` (mean and
    population std, NaN over an empty set), ``collision_cases``, ``timeout_cases``, and ``row``:
    those values formatted as the paper prints them (``"16.10±5.57"``). The metrics are the
    authors' definitions (nav time one step short, intrusions pooled over all danger steps);
    ``nav_time_full_steps`` and ``per_episode_intrusion`` switch to the alternatives.
    ``records=True`` adds the per-episode records.
    """
    planner = None
    fn = None
    reset = None
    if isinstance(policy, str):
        planner = policy
    elif callable(policy):
        user = policy

        def fn(obs: dict) -> tuple[float, float]:
            a = np.asarray(user(obs), dtype=np.float32).reshape(-1)
            if a.shape != (2,):
                raise ValueError(f"policy: returned an action of shape {a.shape}, but (2,) is needed")
            return float(a[0]), float(a[1])

        r = getattr(policy, "reset", None)
        reset = r if callable(r) else None
    else:
        raise config_error("policy", f"{policy!r} is neither a callable (observation → action) nor a planner name")
    spec = make_spec(
        split=split,
        prediction=prediction,
        predictor=predictor,
        predictor_dropout=predictor_dropout,
        predictor_seed=predictor_seed,
        danger_penalty=danger_penalty,
        config=config,
        data_dir=data_dir,
    )
    return _core.evaluate(
        spec,
        policy=fn,
        reset=reset,
        planner=planner,
        name=name,
        nav_time_full_steps=bool(nav_time_full_steps),
        per_episode_intrusion=bool(per_episode_intrusion),
        records=bool(records),
    )
