"""`crowdnav_py.evaluate`: the paper's Table III rows through Python, from the Rust metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import goal_seek

import crowdnav_py
from crowdnav_py import ConfigError

STATS = ["nav_time_s", "path_length_m", "intrusion_ratio_pct", "intrusion_min_dist_m", "intrusion_speed_mps"]


def test_human_driver_test_split_gives_the_published_row_exactly():
    row = crowdnav_py.evaluate("human-driver", split="test")
    assert (row["planner"], row["split"], row["episodes"]) == ("human-driver", "test", 58)
    assert row["row"] == {
        "success_rate": "1.00",
        "collision_rate": "0.00",
        "timeout_rate": "0.00",
        "nav_time_s": "16.10±5.57",
        "path_length_m": "45.83±6.59",
        "intrusion_ratio_pct": "2.54±3.93",
        "intrusion_min_dist_m": "0.62±0.29",
        "intrusion_speed_mps": "2.07±1.66",
    }
    assert row["success_rate"] == 1.0 and row["collision_cases"] == [] and row["timeout_cases"] == []


@pytest.mark.parametrize(
    "split, want",
    [
        ("train", ["19.19±7.85", "51.45±6.25", "3.09±5.29", "0.55±0.40", "1.75±1.68"]),
        ("validation", ["21.84±7.96", "57.07±7.23", "2.48±5.06", "0.56±0.41", "1.87±1.28"]),
        ("all", ["19.02±7.68", "51.26±7.29", "2.89±5.03", "0.56±0.39", "1.81±1.63"]),
    ],
)
def test_human_driver_other_splits(split, want):
    row = crowdnav_py.evaluate("human-driver", split=split)
    assert [row["row"][k] for k in STATS] == want and row["row"]["success_rate"] == "1.00"


def test_a_python_policy_is_scored_as_the_same_rust_planner():
    rust = crowdnav_py.evaluate("goal-seek:0.8", split="test", records=True)
    calls = {"reset": 0, "act": 0}

    class Policy:
        def reset(self):
            calls["reset"] += 1

        def __call__(self, obs):
            calls["act"] += 1
            assert set(obs) == {"robot_node", "temporal_edges", "spatial_edges", "visible_masks", "detected_human_num"}
            return goal_seek(obs, 0.8)

    py = crowdnav_py.evaluate(Policy(), split="test", name="python goal-seek", records=True)
    assert py["planner"] == "python goal-seek"
    assert calls["reset"] == 58 and calls["act"] == sum(r["steps"] for r in py["records"])
    # The published goal-seek reference (spec §13): success 0.55, collision 0.45.
    assert (py["row"]["success_rate"], py["row"]["collision_rate"]) == ("0.55", "0.45")
    for k in ["success_rate", "collision_rate", "timeout_rate", "collision_cases", "timeout_cases", "intrusions_pooled"] + STATS:
        assert py[k] == rust[k], k
    assert [{k: v for k, v in r.items()} for r in py["records"]] == rust["records"]
    assert py["step_compute_time_s"]["mean"] > 0


def test_empty_statistics_are_nan_and_options_switch_the_definitions():
    slow = crowdnav_py.evaluate("goal-seek:0.15", split="test")
    assert slow["success_rate"] == 0.0 and math.isnan(slow["nav_time_s"]["mean"])
    a = crowdnav_py.evaluate("human-driver", split="test")
    b = crowdnav_py.evaluate("human-driver", split="test", nav_time_full_steps=True, per_episode_intrusion=True)
    assert b["nav_time_s"]["mean"] == pytest.approx(a["nav_time_s"]["mean"] + 0.5)
    assert b["intrusions_pooled"] <= a["intrusions_pooled"]


def test_evaluate_errors():
    with pytest.raises(ConfigError, match="^policy:"):
        crowdnav_py.evaluate(3)
    with pytest.raises(ConfigError, match="^planner:.*'human-driver'"):
        crowdnav_py.evaluate("walk")
    with pytest.raises(ConfigError, match="^env.human_driver:"):
        crowdnav_py.evaluate("human-driver", prediction="truth")
    with pytest.raises(ValueError, match="^policy:.*shape"):
        crowdnav_py.evaluate(lambda obs: np.zeros(3))

    def broken(obs):
        raise KeyError("boom")

    with pytest.raises(KeyError, match="boom"):
        crowdnav_py.evaluate(broken)
