"""Bad arguments: a ConfigError (a ValueError) whose message starts with, and whose `field` is,
the argument or config field at fault; nothing panics across the boundary."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import crowdnav_py
from crowdnav_py import ConfigError, CrowdNavEnv, CrowdNavVectorEnv

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "kwargs, field, words",
    [
        ({"split": "dev"}, "split", ["'dev'", "'train'", "'validation'", "'test'", "'all'"]),
        ({"split": 3}, "split", ["string"]),
        ({"prediction": "oracle"}, "prediction", ["'none'", "'truth'", "'inferred'"]),
        ({"danger_penalty": "big"}, "danger_penalty", ["'auto'", "'speed-independent'", "'speed-dependent'"]),
        ({"predictor": "nope"}, "predictor", ["nope", "uaw-pcg", "crowdnav-uaw-pcg", "crowdnav-pcg"]),
        ({"prediction": "inferred"}, "predictor", ["needs a trained predictor", "crowdnav-uaw-pcg"]),
        ({"prediction": "truth", "predictor": "crowdnav-pcg"}, "predictor", ["inferred"]),
        ({"predictor": "crowdnav-pcg", "predictor_dropout": "sometimes"}, "predictor_dropout", ["'on'", "'off'", "'seeded'"]),
        ({"predictor_seed": -1}, "predictor_seed", []),
        ({"human_driver": True, "prediction": "truth"}, "env.human_driver", ["none"]),
        ({"human_driver": "yes"}, "human_driver", ["bool"]),
        ({"config": {"robot": {"speed": 3}}}, "config", ["speed", "v_pref"]),
        ({"config": {"robot": {"v_pref": -1.0}}}, "env.robot.v_pref", ["positive"]),
        ({"config": {"time_step": 0.25}}, "env.time_step", ["0.5"]),
        ({"config": {"reward": {"collision_probability_threshold": 2.0}}}, "env.reward.collision_probability_threshold", ["(0, 1)"]),
        ({"config": {"prediction": "truth", "uncertainty_aware": True}}, "env.uncertainty_aware", ["inferred"]),
        ({"config": 3}, "config", ["TOML"]),
        ({"render_mode": "human"}, "render_mode", []),
    ],
)
def test_bad_arguments_name_their_field(kwargs, field, words):
    with pytest.raises(ConfigError) as e:
        CrowdNavEnv(**kwargs)
    assert isinstance(e.value, ValueError)
    assert e.value.field == field
    msg = str(e.value)
    assert msg.startswith(field + ":"), msg
    for w in words:
        assert w in msg, (w, msg)


def test_gym_make_passes_the_error_through():
    with pytest.raises(ConfigError, match="^split:"):
        gym.make("crowdnav/HBS-v0", split="dev")
    with pytest.raises(ConfigError, match="^num_envs:"):
        gym.make_vec("crowdnav/HBS-v0", num_envs=0)


def test_unknown_keyword_is_a_type_error_naming_it():
    with pytest.raises(TypeError, match="splitt"):
        CrowdNavEnv(splitt="train")


def test_config_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[env]\n[env.robot]\nspeed = 3\n")
    with pytest.raises(ConfigError) as e:
        CrowdNavEnv(config=bad)
    assert e.value.field == "config" and "bad.toml" in str(e.value) and "speed" in str(e.value) and "v_pref" in str(e.value)
    bare = tmp_path / "bare.toml"
    bare.write_text("[run]\nname = 'x'\n")
    with pytest.raises(ConfigError, match=r"no \[env\] table"):
        CrowdNavEnv(config=bare)
    with pytest.raises(FileNotFoundError, match="^config:"):
        CrowdNavEnv(config=tmp_path / "missing.toml")
    # A run config of the project: its [env] table applies, the other tables are ignored.
    env = CrowdNavEnv(config=REPO / "deploy/configs/no_pred.toml")
    assert (env.crowdnav_spec.prediction, env.crowdnav_spec.danger_penalty) == ("none", "speed-independent")
    # Keywords override the file.
    env = CrowdNavEnv(config=REPO / "deploy/configs/no_pred.toml", danger_penalty="speed-dependent", prediction="truth")
    assert (env.crowdnav_spec.prediction, env.crowdnav_spec.danger_penalty, env.crowdnav_spec.width) == ("truth", "speed-dependent", 14)
    # The [run] predictor of an inferred config (the authors' UAW-PCG weights, in the data dir).
    env = CrowdNavEnv(config=REPO / "deploy/configs/uaw_pcg_pred.toml")
    assert (env.crowdnav_spec.predictor, env.crowdnav_spec.width, env.crowdnav_spec.predictor_dropout) == ("uaw-pcg", 42, "on")
    # The resolved table reads back as the same config.
    assert "uncertainty_aware = true" in env.config_toml
    round_trip = tmp_path / "resolved.toml"
    lines = ["[env." + line[1:] if line.startswith("[") else line for line in env.config_toml.splitlines()]
    round_trip.write_text("[env]\n" + "\n".join(lines) + "\n[run]\npredictor = 'uaw-pcg'\n")
    assert CrowdNavEnv(config=round_trip).config_toml == env.config_toml


def test_data_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="^data_dir:.*hbs.csv"):
        CrowdNavEnv(data_dir=tmp_path)


def test_reset_and_step_arguments():
    env = CrowdNavEnv(split="test")
    with pytest.raises(ConfigError, match=r"^options\['scenario'\]: 0 is not a scenario of the test split"):
        env.reset(options={"scenario": 0})
    with pytest.raises(ConfigError, match="^options:"):
        env.reset(options={"level": 3})
    with pytest.raises(ConfigError, match="^seed:"):
        crowdnav_py.CrowdNavVectorEnv(2).reset(seed=[1, 2, 3])
    venv = CrowdNavVectorEnv(2, autoreset_mode="Disabled")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="^action:"):
        venv.step(np.zeros((3, 2)))
    with pytest.raises(ConfigError, match=r"^options\['reset_mask'\]"):
        venv.reset(options={"reset_mask": np.array([1, 0])})
    with pytest.raises(ConfigError, match="^autoreset_mode:"):
        CrowdNavVectorEnv(2, autoreset_mode="Sometimes")
    with pytest.raises(ConfigError, match="^threads:"):
        CrowdNavVectorEnv(2, threads=0)


def test_read_only_buffers_are_an_error_not_a_crash():
    venv = CrowdNavVectorEnv(2, copy=False)
    obs, _ = venv.reset(seed=0)
    obs["spatial_edges"].flags.writeable = False
    with pytest.raises(RuntimeError, match="spatial_edges"):
        venv.step(np.zeros((2, 2), np.float32))
    with pytest.raises(RuntimeError, match="interrupted"):
        venv.step(np.zeros((2, 2), np.float32))
    venv = CrowdNavVectorEnv(2, copy=False)
    obs, _ = venv.reset(seed=0)
    obs["spatial_edges"].shape = (120, 2)
    with pytest.raises(RuntimeError, match="spatial_edges.*reshaped"):
        venv.step(np.zeros((2, 2), np.float32))
