"""A fixed action sequence gives the same trajectory, bit for bit, through Python and through
Rust: the Python env (its own stepping code) against the project's `VecEnv` (auto-reset, seeded
scenario order) and against a bare `CrowdEnv` episode."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import fixed_actions

from crowdnav_py import EVENT_NAMES, CrowdNavEnv, _core

CONFIGS = [
    pytest.param({}, 700, id="none"),
    pytest.param({"prediction": "truth"}, 400, id="truth"),
    pytest.param({"prediction": "none", "split": "test", "danger_penalty": "speed-independent"}, 300, id="test-si"),
    pytest.param({"predictor": "crowdnav-uaw-pcg", "predictor_dropout": "seeded", "split": "validation"}, 120, id="inferred-uaw"),
]
OBS_KEYS = ["robot_node", "temporal_edges", "spatial_edges", "visible_masks", "detected_human_num"]


def _python_run(env, actions, seed):
    """Steps the Python env; after an episode's end resets it (the next scenario of its order)."""
    obs, info = env.reset(seed=seed)
    initial = dict(obs, scenario=info["scenario"])
    rec = {k: [] for k in OBS_KEYS + ["robot_state", "reward", "env_reward", "pred_reward", "done", "event", "scenario"]}
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        rec["reward"].append(r)
        rec["env_reward"].append(info["env_reward"])
        rec["pred_reward"].append(info["pred_reward"])
        rec["done"].append(te or tr)
        rec["event"].append(info["event"])
        if te or tr:
            obs, info = env.reset()
        # The Rust VecEnv has already reset after a terminal step: compare the same state.
        rec["scenario"].append(info["scenario"])
        rec["robot_state"].append(env.robot_state)
        for k in OBS_KEYS:
            rec[k].append(obs[k])
    return initial, {k: np.array(v) for k, v in rec.items()}


@pytest.mark.parametrize("kwargs, steps", CONFIGS)
def test_python_env_steps_exactly_as_the_rust_vec_env(kwargs, steps):
    env = CrowdNavEnv(**kwargs)
    actions = fixed_actions(steps, seed=42)
    seed = 11
    initial, py = _python_run(env, actions, seed)
    rust = _core.rust_vec_env_rollout(env.crowdnav_spec, actions, seed)
    assert int(py["done"].sum()) >= 2, "the sequence should cross episodes"
    for k in OBS_KEYS:
        assert np.array_equal(initial[k], rust["initial"][k]), k
    assert initial["scenario"] == rust["initial"]["scenario"]
    for k in ["reward", "env_reward", "pred_reward", "done", "scenario", "robot_state"] + OBS_KEYS:
        assert py[k].shape == rust[k].shape and np.array_equal(py[k], rust[k]), k
    assert list(py["event"]) == [EVENT_NAMES[c] for c in rust["event"]]


def test_the_vec_env_quirk_differs_only_on_terminal_prediction_rewards():
    """Without the fix, the Rust VecEnv pays a terminal step the r_pred of the next episode's
    first observation (the authors' training); the gymnasium envs never do."""
    env = CrowdNavEnv(prediction="truth")
    actions = fixed_actions(400, seed=42)
    _, py = _python_run(env, actions, 11)
    quirk = _core.rust_vec_env_rollout(env.crowdnav_spec, actions, 11, terminal_reward_from_terminal_state=False)
    differ = py["reward"] != quirk["reward"]
    assert np.all(py["done"][differ])
    assert np.array_equal(py["env_reward"], quirk["env_reward"])


@pytest.mark.parametrize("kwargs", [{}, {"prediction": "truth"}, {"human_driver": True}])
def test_python_env_matches_a_bare_crowd_env_episode(kwargs):
    env = CrowdNavEnv(split="test", **kwargs)
    actions = fixed_actions(300, seed=5)
    for scenario in env.crowdnav_spec.scenario_ids[:5]:
        rust = _core.rust_env_rollout(env.crowdnav_spec, scenario, actions)
        obs, info = env.reset(options={"scenario": scenario})
        assert info["scenario"] == scenario
        for k in OBS_KEYS:
            assert np.array_equal(obs[k], rust["initial"][k]), k
        for t in range(len(rust["reward"])):
            obs, r, te, tr, info = env.step(actions[t])
            assert r == rust["reward"][t] and (te or tr) == rust["done"][t], (scenario, t)
            assert info["event"] == EVENT_NAMES[rust["event"][t]]
            assert np.array_equal(env.robot_state, rust["robot_state"][t])
            for k in OBS_KEYS:
                assert np.array_equal(obs[k], rust[k][t]), (scenario, t, k)
        assert te or tr
