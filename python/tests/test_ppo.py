"""A short cleanrl-style PPO loop (numpy only) runs on the vector env without error. No claim is
made about learning."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from ppo_numpy import train


def test_ppo_runs_a_few_thousand_steps_on_the_vector_env():
    envs = gym.make_vec("crowdnav/HBS-v0", num_envs=16, threads=1)
    stats = train(envs, total_steps=4096, rollout=64, epochs=2, minibatches=4, seed=0)
    assert stats.env_steps >= 4096 and stats.updates == 4
    assert stats.episodes > 0
    assert np.isfinite(stats.policy_loss) and np.isfinite(stats.value_loss)
    assert stats.parameter_change > 0


def test_ppo_runs_on_the_uncertainty_aware_observation():
    envs = gym.make_vec("crowdnav/HBS-v0", num_envs=4, predictor="crowdnav-uaw-pcg", predictor_dropout="on")
    assert envs.single_observation_space["spatial_edges"].shape == (60, 42)
    stats = train(envs, total_steps=512, rollout=64, epochs=1, minibatches=2, seed=1)
    assert stats.env_steps >= 512 and np.isfinite(stats.policy_loss)
