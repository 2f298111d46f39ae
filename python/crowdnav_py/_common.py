"""Shared pieces of the single and vector envs: argument resolution, spaces, info building."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from . import _core

EVENT_NAMES: tuple[str, ...] = tuple(_core.EVENT_NAMES)
_EVENTS = np.array(EVENT_NAMES, dtype=object)
SUCCESS = EVENT_NAMES.index("success")
INTRUSION = EVENT_NAMES.index("intrusion")

# The keyword arguments every env constructor (and `evaluate`) takes.
ENV_KWARGS = (
    "split",
    "prediction",
    "predictor",
    "predictor_dropout",
    "predictor_seed",
    "danger_penalty",
    "human_driver",
    "config",
    "data_dir",
)


def config_error(field: str, message: str) -> _core.ConfigError:
    """A ConfigError (a ValueError) naming `field`, as the Rust side raises them."""
    err = _core.ConfigError(f"{field}: {message}")
    err.field = field
    return err


def _expect(field: str, value: Any, types: tuple[type, ...], what: str) -> None:
    if value is not None and (not isinstance(value, types) or isinstance(value, bool) and bool not in types):
        raise config_error(field, f"{value!r} is not {what}")


def make_spec(
    split: str = "train",
    prediction: str | None = None,
    predictor: str | os.PathLike | None = None,
    predictor_dropout: str | None = None,
    predictor_seed: int = 0,
    danger_penalty: str | None = None,
    human_driver: bool | None = None,
    config: str | os.PathLike | Mapping | None = None,
    data_dir: str | os.PathLike | None = None,
) -> _core.EnvSpec:
    """Resolves the env arguments (defaults, then `config`, then the keywords) in Rust.

    * ``split``: ``"train"``, ``"validation"``, ``"test"`` or ``"all"``.
    * ``prediction``: ``"none"`` (2 features per pedestrian), ``"truth"`` (14), ``"inferred"``
      (14, or 42 with an uncertainty-aware predictor); a ``predictor`` implies ``"inferred"``.
    * ``predictor``: ``"uaw-pcg"``, ``"pcg-itsc2023"`` (alias ``"pcg"``), ``"crowdnav-uaw-pcg"``,
      ``"crowdnav-pcg"`` or a safetensors weights file; ``predictor_dropout`` ``"on"`` (the
      default, as in training: MC dropout, not reproducible across resets), ``"seeded"`` or
      ``"off"``; ``predictor_seed`` its seed.
    * ``danger_penalty``: ``"auto"``, ``"speed-independent"`` or ``"speed-dependent"``.
    * ``human_driver``: replay the logged ego car (actions ignored).
    * ``config``: a crowdnav TOML file (its ``[env]`` table; ``[run] predictor`` too) or a mapping
      with the ``[env]`` table's contents.
    * ``data_dir``: the directory holding ``hbs.csv``; default ``$CROWDNAV_DATA_DIR``, then the
      user cache.
    """
    for field, value in (("split", split), ("prediction", prediction), ("predictor_dropout", predictor_dropout), ("danger_penalty", danger_penalty)):
        _expect(field, value, (str,), "a string")
    _expect("predictor", predictor, (str, os.PathLike), "a name or a path")
    _expect("data_dir", data_dir, (str, os.PathLike), "a path")
    _expect("human_driver", human_driver, (bool, np.bool_), "a bool")
    if isinstance(predictor_seed, bool) or not isinstance(predictor_seed, (int, np.integer)) or predictor_seed < 0:
        raise config_error("predictor_seed", f"{predictor_seed!r} is not a non-negative integer")
    config_path = config_json = None
    if isinstance(config, Mapping):
        try:
            config_json = json.dumps(dict(config))
        except (TypeError, ValueError) as e:
            raise config_error("config", f"the mapping cannot be read: {e}") from None
    elif isinstance(config, (str, os.PathLike)):
        config_path = os.fspath(config)
    elif config is not None:
        raise config_error("config", f"{config!r} is neither a TOML file path nor a mapping")
    return _core.EnvSpec(
        split=split,
        prediction=prediction,
        predictor=None if predictor is None else os.fspath(predictor),
        predictor_dropout=predictor_dropout,
        predictor_seed=int(predictor_seed),
        danger_penalty=danger_penalty,
        human_driver=None if human_driver is None else bool(human_driver),
        config=config_path,
        config_json=config_json,
        data_dir=None if data_dir is None else os.fspath(data_dir),
    )


def observation_space(spec: _core.EnvSpec) -> spaces.Dict:
    """The policy input of the paper (CrowdNav++ keys), one env.

    ``robot_node`` ``[px, py, radius, gx, gy, v_pref, theta]``; ``temporal_edges`` ``[vx, vy]``;
    ``spatial_edges`` one row per pedestrian slot (``spec.width`` = 2, 14 or 42 features: offset,
    predicted offsets, covariances), sorted by distance, absent rows filled with
    ``spec.padding_value``; ``visible_masks`` true for the visible rows; ``detected_human_num`` the
    authors' count (visible pedestrians, 1 when none is visible). With ``consider_vehicles`` also
    ``vehicle_edges`` and ``detected_vehicle_num``.
    """
    bound = max(float(_core.OBSERVATION_BOUND), abs(spec.padding_value))
    m, w, v = spec.max_pedestrians, spec.width, spec.max_vehicles
    # Per column: the predicted covariances (UAW-PCG rows) reach beyond the other features.
    rows = np.broadcast_to(np.maximum(np.asarray(spec.spatial_bounds, np.float32), np.float32(bound)), (m, w))

    def box(*shape: int) -> spaces.Box:
        return spaces.Box(-bound, bound, shape, np.float32)

    d = {
        "robot_node": box(7),
        "temporal_edges": box(2),
        "spatial_edges": spaces.Box(-rows, rows, (m, w), np.float32),
        "visible_masks": spaces.Box(0, 1, (m,), np.bool_),
        "detected_human_num": spaces.Box(1.0, float(m), (1,), np.float32),
    }
    if v > 0:
        d["vehicle_edges"] = box(v, 2)
        d["detected_vehicle_num"] = spaces.Box(0.0, float(v), (1,), np.float32)
    return spaces.Dict(d)


def action_space() -> spaces.Box:
    """``[speed fraction, heading-change fraction]``; the env scales by v_max and Δθ_max and clips."""
    return spaces.Box(-1.0, 1.0, (2,), np.float32)


def core_seed(seed: int) -> int:
    """A gymnasium seed (any non-negative int) as the u64 that seeds the scenario order."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise config_error("seed", f"{seed!r} is not a non-negative integer")
    return int(seed) & 0xFFFF_FFFF_FFFF_FFFF


def step_info(out: dict[str, np.ndarray], mask: np.ndarray, scenario: np.ndarray) -> dict[str, np.ndarray]:
    """The step infos of the envs in `mask`, batched as gymnasium's vector envs batch infos
    (each key an array over all envs plus its `_key` mask; keys no env has are absent)."""
    info: dict[str, np.ndarray] = {}
    if not mask.any():
        return info
    codes = out["event"]
    events = np.full(mask.shape[0], None, dtype=object)
    events[mask] = _EVENTS[codes[mask]]
    info["event"], info["_event"] = events, mask.copy()
    info["scenario"], info["_scenario"] = np.where(mask, scenario, 0), mask.copy()
    info["env_reward"], info["_env_reward"] = np.where(mask, out["env_reward"], 0.0), mask.copy()
    info["pred_reward"], info["_pred_reward"] = np.where(mask, out["pred_reward"], 0.0), mask.copy()
    info["is_success"], info["_is_success"] = mask & (codes == SUCCESS), mask.copy()
    intrusion = mask & (codes == INTRUSION)
    if intrusion.any():
        info["dmin"], info["_dmin"] = np.where(intrusion, out["dmin"], 0.0), intrusion
        info["speed"], info["_speed"] = np.where(intrusion, out["speed"], 0.0), intrusion.copy()
    return info


def single_step_info(out: dict[str, np.ndarray], i: int = 0) -> dict[str, Any]:
    """The step info of env `i`: the paper's event and the reward parts."""
    code = int(out["event"][i])
    info: dict[str, Any] = {
        "event": EVENT_NAMES[code],
        "scenario": int(out["step_scenario"][i]),
        "env_reward": float(out["env_reward"][i]),
        "pred_reward": float(out["pred_reward"][i]),
        "is_success": code == SUCCESS,
    }
    if code == INTRUSION:
        info["dmin"] = float(out["dmin"][i])
        info["speed"] = float(out["speed"][i])
    return info
