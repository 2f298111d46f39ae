"""`CrowdNavVectorEnv`: N envs stepped in Rust in one call (rayon), as a `gymnasium.vector.VectorEnv`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _core
from ._common import action_space, config_error, core_seed, make_spec, observation_space, step_info


class CrowdNavVectorEnv(VectorEnv):
    """``num_envs`` :class:`~crowdnav_py.CrowdNavEnv` s in one Rust object.

    It behaves as ``gymnasium.vector.SyncVectorEnv`` over ``num_envs`` single envs of the same
    arguments would (same observations, rewards, flags and infos, env ``i`` of ``reset(seed=s)``
    seeded with ``s + i``), but one ``step`` call steps every env in Rust, on ``threads`` rayon
    workers, with all prediction requests in one batch. ``threads`` defaults to 1, the envs
    stepped inline: a step without prediction costs about a microsecond per env, less than
    handing a few dozen envs to other workers and back (measured on 2 busy cores, 16 envs: 254 k
    steps/s on 1 thread, 117 k on 2), and the trained predictor answers the batch in one call on
    one thread. More threads pay for vectors of hundreds of envs. Observations are written by Rust into numpy arrays this object owns;
    ``copy=True`` (the default, as in gymnasium) returns copies of them, ``copy=False`` the
    arrays themselves, overwritten by the next call. Actions are read in place when they are a
    C-contiguous float32 array of shape ``(num_envs, 2)``.

    ``autoreset_mode``: ``NEXT_STEP`` (gymnasium's default: the step after an episode's end
    resets that env, ignoring its action, with reward 0), ``SAME_STEP`` (reset at once; the
    terminal observation and info in ``info["final_obs"]`` / ``info["final_info"]``) or
    ``DISABLED`` (reset with ``reset(options={"reset_mask": mask})``). The other keyword
    arguments are those of :func:`crowdnav_py.make_spec`.
    """

    def __init__(
        self,
        num_envs: int = 16,
        *,
        threads: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        copy: bool = True,
        render_mode: str | None = None,
        **spec: Any,
    ) -> None:
        super().__init__()
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise config_error("num_envs", f"{num_envs!r}, but at least one env is needed")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1):
            raise config_error("threads", f"{threads!r} is not a positive integer")
        if isinstance(autoreset_mode, str) and not isinstance(autoreset_mode, AutoresetMode):
            try:
                autoreset_mode = AutoresetMode(autoreset_mode)
            except ValueError:
                raise config_error("autoreset_mode", f"{autoreset_mode!r} is not one of {[m.value for m in AutoresetMode]}") from None
        if not isinstance(autoreset_mode, AutoresetMode):
            raise config_error("autoreset_mode", f"{autoreset_mode!r} is not an AutoresetMode")
        if render_mode is not None:
            raise config_error("render_mode", f"{render_mode!r}: this env does not render (the `crowdnav render` CLI draws episodes)")
        self.crowdnav_spec = make_spec(**spec)
        self.num_envs = int(num_envs)
        self.threads = 1 if threads is None else int(threads)
        self.copy = bool(copy)
        self.autoreset_mode = autoreset_mode
        self.render_mode = None
        self.metadata = {"render_modes": [], "render_fps": 2, "autoreset_mode": autoreset_mode}
        self.single_observation_space = observation_space(self.crowdnav_spec)
        self.single_action_space = action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        seeds = [int(s) for s in np.random.SeedSequence().generate_state(self.num_envs, dtype=np.uint64)]
        self._core = _core.VecCore(self.crowdnav_spec, self.num_envs, self.threads, autoreset_mode.value, seeds)
        bufs = self._core.buffers()
        self._obs_bufs: dict[str, np.ndarray] = bufs["obs"]
        self._final_bufs: dict[str, np.ndarray] | None = bufs.get("final_obs")
        self._out: dict[str, np.ndarray] = bufs["out"]
        self._all = np.ones(self.num_envs, dtype=np.bool_)

    def _observations(self) -> dict[str, np.ndarray]:
        if self.copy:
            return {k: v.copy() for k, v in self._obs_bufs.items()}
        return self._obs_bufs

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        n = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [seed + i for i in range(n)]
            super().reset(seed=int(seed))
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise config_error("seed", f"{len(seeds)} seeds, but there are {n} envs")
        core_seeds = [None if s is None else core_seed(s) for s in seeds]
        mask = None
        scenarios = None
        if options:
            unknown = set(options) - {"reset_mask", "scenario"}
            if unknown:
                raise config_error("options", f"unknown key(s) {sorted(unknown)}; the env knows 'reset_mask' and 'scenario'")
            if "reset_mask" in options:
                mask = options["reset_mask"]
                if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (n,):
                    raise config_error("options['reset_mask']", f"must be a numpy bool array of shape ({n},)")
                if not mask.any():
                    raise config_error("options['reset_mask']", "has no True value")
            if options.get("scenario") is not None:
                sc = options["scenario"]
                sc_list = [sc] * n if isinstance(sc, (int, np.integer)) else list(sc)
                if len(sc_list) != n:
                    raise config_error("options['scenario']", f"{len(sc_list)} ids, but there are {n} envs")
                for s in sc_list:
                    if s is not None and (isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0):
                        raise config_error("options['scenario']", f"{s!r} is not a scenario id")
                scenarios = [None if s is None else int(s) for s in sc_list]
        self._core.reset(core_seeds, None if mask is None else [bool(m) for m in mask], scenarios)
        m = self._all if mask is None else mask
        info = {"scenario": np.where(m, self._out["obs_scenario"], 0), "_scenario": m.copy()}
        return self._observations(), info

    def step(self, actions: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"action: shape {a.shape}, but the action space is ({self.num_envs}, 2)")
        if not a.flags.c_contiguous:
            a = np.ascontiguousarray(a)
        self._core.step(a)
        out = self._out
        info = self._step_infos(out)
        return self._observations(), out["reward"].copy(), out["terminated"].copy(), out["truncated"].copy(), info

    def _step_infos(self, out: dict[str, np.ndarray]) -> dict[str, Any]:
        stepped = out["stepped"]
        scenario = out["obs_scenario"]
        if self.autoreset_mode is AutoresetMode.SAME_STEP:
            done = out["terminated"] | out["truncated"]
            info = step_info(out, stepped & ~done, scenario)
            info["scenario"], info["_scenario"] = scenario.copy(), self._all.copy()
            if done.any():
                final_obs = np.full(self.num_envs, None, dtype=object)
                assert self._final_bufs is not None
                for i in np.flatnonzero(done):
                    final_obs[i] = {k: v[i].copy() for k, v in self._final_bufs.items()}
                info["final_obs"], info["_final_obs"] = final_obs, done.copy()
                info["final_info"], info["_final_info"] = step_info(out, done, out["step_scenario"]), done.copy()
            return info
        info = step_info(out, stepped, scenario)
        # NextStep resets carry the reset info: only the scenario id.
        info["scenario"], info["_scenario"] = scenario.copy(), self._all.copy()
        return info

    @property
    def robot_states(self) -> np.ndarray:
        """The AVs' ``[px, py, vx, vy, v, theta]``, shape ``(num_envs, 6)``."""
        return self._core.robot_states()

    @property
    def config_toml(self) -> str:
        """The resolved ``[env]`` table, every value included."""
        return self.crowdnav_spec.config_toml()

    def close_extras(self, **kwargs: Any) -> None:
        self._core = None
