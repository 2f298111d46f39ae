"""crowdnav_py: the HBS shared-space crowd-navigation simulator (Rust, ``crowdnav-env``) as a
gymnasium environment.

>>> import gymnasium as gym, crowdnav_py
>>> env = gym.make("crowdnav/HBS-v0", split="train", prediction="none")
>>> obs, info = env.reset(seed=0)
>>> envs = gym.make_vec("crowdnav/HBS-v0", num_envs=16)      # CrowdNavVectorEnv, stepped in Rust
>>> row = crowdnav_py.evaluate("human-driver", split="test")  # the paper's Table III row

Importing the package registers ``crowdnav/HBS-v0`` (single env: :class:`CrowdNavEnv`, vector
env: :class:`CrowdNavVectorEnv`); ``gym.make("crowdnav_py:crowdnav/HBS-v0")`` imports it for you.
"""

from __future__ import annotations

import gymnasium as _gym

from . import _core
from ._common import EVENT_NAMES, action_space, make_spec, observation_space
from ._core import OBSERVATION_BOUND, PREDICTORS, SPLITS, ConfigError, EnvSpec, ResetNeeded, __version__
from .env import CrowdNavEnv
from .evaluate import evaluate
from .vector import CrowdNavVectorEnv

ENV_ID = "crowdnav/HBS-v0"

__all__ = [
    "ENV_ID",
    "EVENT_NAMES",
    "OBSERVATION_BOUND",
    "PREDICTORS",
    "SPLITS",
    "ConfigError",
    "CrowdNavEnv",
    "CrowdNavVectorEnv",
    "EnvSpec",
    "ResetNeeded",
    "__version__",
    "action_space",
    "evaluate",
    "make_spec",
    "observation_space",
]

if ENV_ID not in _gym.registry:
    _gym.register(
        id=ENV_ID,
        entry_point="crowdnav_py.env:CrowdNavEnv",
        vector_entry_point="crowdnav_py.vector:CrowdNavVectorEnv",
    )
