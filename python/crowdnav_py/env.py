"""`CrowdNavEnv`: one HBS crowd-navigation env as a `gymnasium.Env`."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from . import _core
from ._common import action_space, config_error, core_seed, make_spec, observation_space, single_step_info


class CrowdNavEnv(gym.Env):
    """The AV among the HBS pedestrians (Golchoubian et al., T-IV 2024), simulated in Rust.

    Each episode replays one scenario of the split; ``reset(seed=s)`` seeds the scenario order (a
    shuffled pass through the split, reshuffled when used up: the order the Rust ``VecEnv`` gives
    its env 0 with seed ``s``), ``reset()`` goes on with it, and
    ``reset(options={"scenario": id})`` starts the scenario with that id.

    ``step`` returns ``terminated`` on success and collisions and ``truncated`` on the time-out
    (the scenario's length + ``extended_time_out`` frames). ``info["event"]`` is the paper's
    event of the step: ``"nothing"``, ``"intrusion"`` (with ``dmin``, the smallest surface
    distance, and ``speed``, the AV speed), ``"success"``, ``"collision"``,
    ``"vehicle_collision"`` or ``"timeout"``; ``env_reward`` and ``pred_reward`` split the reward
    (``pred_reward`` is r_pred, the prediction or collision-probability reward), ``is_success``
    is for SB3, ``scenario`` is the scenario id. The keyword arguments are those of
    :func:`crowdnav_py.make_spec`.
    """

    metadata: dict[str, Any] = {"render_modes": [], "render_fps": 2}

    def __init__(self, render_mode: str | None = None, **spec: Any) -> None:
        if render_mode is not None:
            raise config_error("render_mode", f"{render_mode!r}: this env does not render (the `crowdnav render` CLI draws episodes)")
        self.crowdnav_spec = make_spec(**spec)
        self.render_mode = None
        self.observation_space = observation_space(self.crowdnav_spec)
        self.action_space = action_space()
        self._core = _core.VecCore(self.crowdnav_spec, 1, 1, "Disabled", [0])
        bufs = self._core.buffers()
        self._obs_bufs: dict[str, np.ndarray] = bufs["obs"]
        self._out: dict[str, np.ndarray] = bufs["out"]
        self._scenario_seeded = False

    def _observation(self) -> dict[str, np.ndarray]:
        return {k: v[0].copy() for k, v in self._obs_bufs.items()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        scenario = None
        if options:
            unknown = set(options) - {"scenario"}
            if unknown:
                raise config_error("options", f"unknown key(s) {sorted(unknown)}; the env knows 'scenario' (a scenario id)")
            scenario = options.get("scenario")
            if scenario is not None and (isinstance(scenario, bool) or not isinstance(scenario, (int, np.integer)) or scenario < 0):
                raise config_error("options['scenario']", f"{scenario!r} is not a scenario id")
        if seed is not None:
            s = core_seed(seed)
        elif not self._scenario_seeded:
            # Unseeded first reset: gymnasium seeded np_random from entropy.
            s = int(self.np_random.integers(0, 2**63))
        else:
            s = None
        self._scenario_seeded = True
        self._core.reset([s], None, None if scenario is None else [int(scenario)])
        return self._observation(), {"scenario": int(self._out["obs_scenario"][0])}

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float32)
        if a.shape != (2,):
            raise ValueError(f"action: shape {a.shape}, but the action space is (2,): [speed fraction, heading-change fraction]")
        self._core.step(a.reshape(1, 2))
        out = self._out
        return (
            self._observation(),
            float(out["reward"][0]),
            bool(out["terminated"][0]),
            bool(out["truncated"][0]),
            single_step_info(out),
        )

    def close(self) -> None:
        super().close()

    @property
    def robot_state(self) -> np.ndarray:
        """The AV's ``[px, py, vx, vy, v, theta]`` (float32)."""
        return self._core.robot_states()[0]

    @property
    def episode_steps(self) -> int:
        """``step()`` calls since the last reset."""
        return self._core.episode_steps()[0]

    @property
    def distance_to_goal(self) -> float:
        return self._core.distances_to_goal()[0]

    @property
    def config_toml(self) -> str:
        """The resolved ``[env]`` table, every value included."""
        return self.crowdnav_spec.config_toml()
