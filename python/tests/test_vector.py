"""The vector env: it behaves exactly as gymnasium's SyncVectorEnv over single envs, in every
autoreset mode, and passes gymnasium's checks that apply to a vector env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.utils.passive_env_checker import check_action_space, check_observation_space

try:
    from gymnasium.utils.passive_env_checker import data_shares_objects
except ImportError:  # gymnasium < 1.4 (the last for Python 3.9 is 1.1)

    def data_shares_objects(a, b) -> bool:
        if type(a) is not type(b):
            return False
        if isinstance(a, dict):
            return a is b or any(data_shares_objects(a[k], b[k]) for k in a.keys() & b.keys())
        if isinstance(a, tuple):
            return any(data_shares_objects(x, y) for x, y in zip(a, b))
        if isinstance(a, np.ndarray):
            return a is b if a.dtype == object else bool(np.shares_memory(a, b))
        return False

from gymnasium.vector import AutoresetMode, SyncVectorEnv
from helpers import fixed_actions

from crowdnav_py import CrowdNavEnv, CrowdNavVectorEnv

CONFIGS = [
    pytest.param({}, 400, id="none"),
    pytest.param({"prediction": "truth", "split": "validation"}, 200, id="truth"),
    pytest.param({"predictor": "crowdnav-uaw-pcg", "predictor_dropout": "seeded", "split": "test"}, 60, id="inferred-uaw"),
]


def _sync(n, mode, kwargs):
    return SyncVectorEnv([lambda: CrowdNavEnv(**kwargs) for _ in range(n)], autoreset_mode=mode)


def _same(a, b, what):
    assert data_equivalence(a, b, exact=True), what


@pytest.mark.parametrize("kwargs, steps", CONFIGS)
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED])
def test_matches_sync_vector_env_of_single_envs(kwargs, steps, mode):
    n = 4
    ours = CrowdNavVectorEnv(n, autoreset_mode=mode, threads=2, **kwargs)
    ref = _sync(n, mode, kwargs)
    assert ours.single_observation_space == ref.single_observation_space
    assert ours.observation_space == ref.observation_space and ours.action_space == ref.action_space
    _same(ours.reset(seed=9), ref.reset(seed=9), "reset")
    ends = 0
    for t, a in enumerate(fixed_actions(steps, seed=3, n=n)):
        got, want = ours.step(a), ref.step(a)
        for k, (x, y) in enumerate(zip(got, want)):
            _same(x, y, f"step {t}, item {k}")
        done = got[2] | got[3]
        ends += int(done.sum())
        if mode is AutoresetMode.DISABLED and done.any():
            _same(ours.reset(options={"reset_mask": done}), ref.reset(options={"reset_mask": done.copy()}), f"masked reset at {t}")
    assert ends > 0, "the sequence should end some episodes"
    # A reset with per-env seeds, and with one scenario id for all (SyncVectorEnv hands every env
    # the same options).
    ids = ours.crowdnav_spec.scenario_ids
    _same(ours.reset(seed=[1, 2, None, 4]), ref.reset(seed=[1, 2, None, 4]), "per-env seeds")
    _same(ours.reset(options={"scenario": ids[2]}), ref.reset(options={"scenario": ids[2]}), "scenario")
    # Ours also takes one id per env (None: the next of that env's order).
    obs, info = ours.reset(options={"scenario": [ids[0], None, ids[2], None]})
    assert info["scenario"][0] == ids[0] and info["scenario"][2] == ids[2]


def check_vector_env(venv: gym.vector.VectorEnv, seed: int = 123) -> None:
    """gymnasium.utils.env_checker.check_env's checks, for a vector env (gymnasium 1.4 has no
    vector checker): spaces, reset and step determinism under a seed, data within the spaces,
    types, and no returned data shared between calls (copy=True)."""
    check_observation_space(venv.single_observation_space)
    check_action_space(venv.single_action_space)
    assert venv.observation_space == gym.vector.utils.batch_space(venv.single_observation_space, venv.num_envs)
    assert venv.action_space == gym.vector.utils.batch_space(venv.single_action_space, venv.num_envs)
    assert isinstance(venv.metadata["autoreset_mode"], AutoresetMode)
    obs_1, info_1 = venv.reset(seed=seed)
    assert obs_1 in venv.observation_space and isinstance(info_1, dict)
    obs_2, _ = venv.reset()
    obs_3, _ = venv.reset(seed=seed)
    obs_4, _ = venv.reset()
    assert data_equivalence(obs_1, obs_3, exact=True) and data_equivalence(obs_2, obs_4, exact=True)
    venv.action_space.seed(seed)
    action = venv.action_space.sample()
    venv.reset(seed=seed)
    first = venv.step(action)
    venv.reset(seed=seed)
    second = venv.step(action)
    assert data_equivalence(first, second, exact=True)
    obs, rew, term, trunc, info = first
    assert obs in venv.observation_space
    assert rew.dtype == np.float64 and rew.shape == (venv.num_envs,)
    assert term.dtype == np.bool_ and trunc.dtype == np.bool_ and isinstance(info, dict)
    calls = [venv.reset(seed=seed)]
    for _ in range(3):
        o, _, _, _, i = venv.step(venv.action_space.sample())
        calls.append((o, i))
    for j, (o1, i1) in enumerate(calls):
        for o2, i2 in calls[j + 1 :]:
            assert not data_shares_objects(o1, o2) and not data_shares_objects(i1, i2)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_checks(mode):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = gym.make_vec("crowdnav/HBS-v0", num_envs=16, vector_kwargs=None, autoreset_mode=mode)
        assert isinstance(venv.unwrapped, CrowdNavVectorEnv)
        check_vector_env(venv)
        check_vector_env(CrowdNavVectorEnv(3, prediction="truth", autoreset_mode=mode))


def test_make_vec_modes():
    venv = gym.make_vec("crowdnav/HBS-v0", num_envs=4, split="test")
    assert isinstance(venv, CrowdNavVectorEnv) and venv.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert venv.crowdnav_spec.split == "test" and venv.num_envs == 4
    sync = gym.make_vec("crowdnav/HBS-v0", num_envs=2, vectorization_mode="sync")
    assert isinstance(sync, SyncVectorEnv)


def test_copy_false_shares_the_rust_written_arrays():
    venv = CrowdNavVectorEnv(4, copy=False, threads=1)
    obs0, _ = venv.reset(seed=0)
    snapshot = {k: v.copy() for k, v in obs0.items()}
    obs1 = venv.step(np.full((4, 2), 0.5, np.float32))[0]
    assert obs1 is obs0 and all(obs1[k] is obs0[k] for k in obs0)
    assert not np.array_equal(snapshot["robot_node"], obs1["robot_node"])
    copied = CrowdNavVectorEnv(4, copy=True)
    a, _ = copied.reset(seed=0)
    b = copied.step(np.full((4, 2), 0.5, np.float32))[0]
    assert not data_shares_objects(a, b)
    assert data_equivalence(snapshot, a, exact=True) and data_equivalence(obs1, b, exact=True)


def test_thread_count_does_not_change_results():
    actions = fixed_actions(150, seed=8, n=16)
    runs = []
    for threads in (1, 2, 4):
        venv = CrowdNavVectorEnv(16, threads=threads, prediction="truth")
        out = [venv.reset(seed=4)]
        out += [venv.step(a) for a in actions]
        runs.append(out)
    assert data_equivalence(runs[0], runs[1], exact=True) and data_equivalence(runs[0], runs[2], exact=True)


def test_actions_in_other_layouts_are_accepted():
    a = CrowdNavVectorEnv(2, threads=1)
    b = CrowdNavVectorEnv(2, threads=1)
    a.reset(seed=1)
    b.reset(seed=1)
    act = np.asfortranarray(np.array([[0.5, 0.1], [0.2, -0.3]], dtype=np.float64))
    assert data_equivalence(a.step(act), b.step(act.astype(np.float32).copy()), exact=True)
    assert data_equivalence(a.step(act.tolist()), b.step(np.ascontiguousarray(act, dtype=np.float32)), exact=True)
