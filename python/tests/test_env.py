"""The single env: gymnasium's own checker, the spaces, termination vs truncation, the info."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import goal_seek

import crowdnav_py
from crowdnav_py import CrowdNavEnv, ResetNeeded

CONFIGS = [
    pytest.param({}, id="none"),
    pytest.param({"prediction": "truth"}, id="truth"),
    pytest.param({"split": "test", "danger_penalty": "speed-independent"}, id="test-split-si"),
    pytest.param({"predictor": "crowdnav-uaw-pcg", "predictor_dropout": "seeded"}, id="inferred-uaw"),
]


@pytest.mark.parametrize("kwargs", CONFIGS)
def test_gymnasium_check_env_passes_without_warnings(kwargs):
    env = gym.make("crowdnav/HBS-v0", **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


def test_make_builds_the_registered_env_and_the_module_prefix_imports_it():
    env = gym.make("crowdnav_py:crowdnav/HBS-v0", split="validation")
    assert isinstance(env.unwrapped, CrowdNavEnv)
    assert env.unwrapped.crowdnav_spec.split == "validation"
    assert gym.spec("crowdnav/HBS-v0").vector_entry_point == "crowdnav_py.vector:CrowdNavVectorEnv"


@pytest.mark.parametrize(
    "kwargs, width, uaw",
    [
        ({}, 2, False),
        ({"prediction": "truth"}, 14, False),
        ({"predictor": "crowdnav-pcg"}, 14, False),
        ({"prediction": "inferred", "predictor": "crowdnav-uaw-pcg"}, 42, True),
    ],
)
def test_observation_dict_and_action_box(kwargs, width, uaw):
    env = gym.make("crowdnav/HBS-v0", **kwargs)
    sp = env.observation_space
    assert set(sp.spaces) == {"robot_node", "temporal_edges", "spatial_edges", "visible_masks", "detected_human_num"}
    assert sp["robot_node"].shape == (7,) and sp["temporal_edges"].shape == (2,)
    assert sp["spatial_edges"].shape == (60, width) and sp["visible_masks"].dtype == np.bool_
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    spec = env.unwrapped.crowdnav_spec
    assert (spec.width, spec.uncertainty_aware) == (width, uaw)
    # The predicted covariances (UAW rows: the dummy identity at 2..6, then one 2x2 per step from 18)
    # may reach far beyond the other features, and the space says so, column by column.
    high = sp["spatial_edges"].high[0]
    covariance = np.zeros(width, bool)
    if uaw:
        covariance[2:6] = covariance[18:] = True
    assert np.all(high[covariance] == np.float32(1e12)) and np.all(high[~covariance] == crowdnav_py.OBSERVATION_BOUND)
    obs, info = env.reset(seed=3)
    assert obs in sp and isinstance(info["scenario"], int)
    # Padding: rows past the visible ones hold the padding value; the mask marks the visible rows.
    n = int(obs["visible_masks"].sum())
    assert obs["detected_human_num"][0] == max(n, 1)
    assert np.all(obs["spatial_edges"][n:] == spec.padding_value)
    # robot_node = [px, py, radius, gx, gy, v_pref, theta]
    assert obs["robot_node"][2] == 1.0 and abs(obs["robot_node"][5] - 15 / 3.6) < 1e-6


def _cases():
    fast = crowdnav_py.evaluate("goal-seek:0.8", split="test", records=True)
    slow = crowdnav_py.evaluate("goal-seek:0.15", split="test")
    success = next(r["scenario"] for r in fast["records"] if r["outcome"] == "success")
    return [(success, 0.8, "success"), (fast["collision_cases"][0], 0.8, "collision"), (slow["timeout_cases"][0], 0.15, "timeout")]


def test_success_and_collision_terminate_and_the_timeout_truncates():
    env = CrowdNavEnv(split="test")
    seen_intrusion = False
    for scenario, fraction, event in _cases():
        obs, info = env.reset(options={"scenario": scenario})
        assert info == {"scenario": scenario}
        steps = 0
        while True:
            obs, reward, terminated, truncated, info = env.step(goal_seek(obs, fraction))
            steps += 1
            assert isinstance(reward, float) and info["scenario"] == scenario
            assert info["env_reward"] + info["pred_reward"] == reward
            if terminated or truncated:
                break
            assert info["event"] in ("nothing", "intrusion")
            if info["event"] == "intrusion":
                seen_intrusion = True
                assert 0.0 <= info["dmin"] < 1.0 and info["speed"] >= 0.0
            else:
                assert "dmin" not in info
        assert info["event"] == event, (scenario, info)
        assert (terminated, truncated) == (event != "timeout", event == "timeout")
        assert info["is_success"] == (event == "success")
        assert steps == env.episode_steps
        with pytest.raises(ResetNeeded):
            env.step(np.zeros(2, np.float32))
    assert seen_intrusion


def test_reset_seed_fixes_the_scenario_order_and_a_pass_covers_the_split():
    env = CrowdNavEnv(split="test")
    ids = env.crowdnav_spec.scenario_ids

    def order(seed):
        out = [env.reset(seed=seed)[1]["scenario"]]
        out += [env.reset()[1]["scenario"] for _ in range(len(ids) - 1)]
        return out

    a = order(5)
    assert a == order(5) and a != order(6)
    assert sorted(a) == sorted(ids)
    # The next pass is a fresh shuffle of the same ids.
    nxt = [env.reset()[1]["scenario"] for _ in range(len(ids))]
    assert sorted(nxt) == sorted(ids) and nxt != a


def test_step_before_reset_and_bad_actions_raise():
    env = CrowdNavEnv()
    with pytest.raises(ResetNeeded, match="reset"):
        env.step([0.5, 0.0])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step([0.5, 0.0, 1.0])
    with pytest.raises(ValueError, match="finite"):
        env.step([np.nan, 0.0])
    # Through gym.make, the order enforcer speaks first.
    wrapped = gym.make("crowdnav/HBS-v0")
    with pytest.raises(gym.error.ResetNeeded):
        wrapped.step([0.0, 0.0])


def test_out_of_range_actions_are_clipped_by_the_env():
    a, b = CrowdNavEnv(), CrowdNavEnv()
    a.reset(seed=1)
    b.reset(seed=1)
    oa = a.step([5.0, -3.0])[0]
    ob = b.step([1.0, -1.0])[0]
    assert all(np.array_equal(oa[k], ob[k]) for k in oa)


def test_human_driver_replay_ignores_actions():
    a, b = CrowdNavEnv(split="test", human_driver=True), CrowdNavEnv(split="test", human_driver=True)
    a.reset(seed=2)
    b.reset(seed=2)
    for _ in range(10):
        ra = a.step([1.0, 1.0])
        rb = b.step([-1.0, 0.0])
        assert ra[1] == rb[1] and np.array_equal(ra[0]["robot_node"], rb[0]["robot_node"])


def test_inferred_prediction_gives_the_collision_probability_reward():
    env = CrowdNavEnv(predictor="crowdnav-uaw-pcg", predictor_dropout="seeded", split="test")
    assert env.crowdnav_spec.predictor == "crowdnav-uaw-pcg" and env.crowdnav_spec.width == 42
    pred = []
    for scenario in env.crowdnav_spec.scenario_ids[:6]:
        obs, _ = env.reset(options={"scenario": scenario})
        while True:
            obs, r, te, tr, info = env.step(goal_seek(obs, 0.8))
            pred.append(info["pred_reward"])
            n = int(obs["visible_masks"].sum())
            if n:
                row = obs["spatial_edges"][0]
                assert np.array_equal(row[2:6], [1.0, 0.0, 0.0, 1.0])  # the dummy identity
                cov = row[18:22]
                assert cov[0] > 0 and cov[3] > 0  # predicted variances
            if te or tr:
                break
    pred = np.array(pred)
    assert np.all(pred <= 0.0) and np.any(pred < 0.0)
    # r_pred = 2·r_c / 2^(k+2) for the first step k with a likely collision: −10, −5, −2.5, …
    assert set(np.unique(pred[pred < 0])) <= {-10.0 / 2**k for k in range(6)}


def test_other_vehicles_add_their_keys():
    env = gym.make("crowdnav/HBS-v0", config={"consider_vehicles": True})
    sp = env.observation_space
    assert sp["vehicle_edges"].shape == (15, 2) and sp["detected_vehicle_num"].shape == (1,)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    k = int(obs["detected_vehicle_num"][0])
    assert np.all(obs["vehicle_edges"][k:] == 30.0)
