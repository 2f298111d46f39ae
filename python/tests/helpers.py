"""Drivers shared by the tests."""

from __future__ import annotations

import ctypes
import ctypes.util
import math

import numpy as np

# Rust's `f32::atan2` calls the C library's `atan2f`. numpy's float32 arctan2 may take a SIMD
# path (AVX-512 machines) that differs in the last bit, so the bit-exact twin calls libm too.
_libm = ctypes.CDLL(ctypes.util.find_library("m"))
_libm.atan2f.restype = ctypes.c_float
_libm.atan2f.argtypes = [ctypes.c_float, ctypes.c_float]


def wrap_to_pi(a: float) -> float:
    """`crowdnav_env::sim::wrap_to_pi`: (a + π) mod 2π − π, with −π mapped to π."""
    w = (a + math.pi) % math.tau - math.pi
    return math.pi if w == -math.pi else w


def goal_seek(obs: dict, fraction: float = 0.8, max_heading_change: float = 0.1) -> np.ndarray:
    """The Rust `GoalSeek` planner, operation for operation (float32 bearing, float64 turn)."""
    px, py, _, gx, gy, _, theta = (np.float32(v) for v in obs["robot_node"])
    bearing = _libm.atan2f(float(gy - py), float(gx - px))
    turn = wrap_to_pi(bearing - float(theta)) / max_heading_change
    return np.array([fraction, min(max(turn, -1.0), 1.0)], dtype=np.float32)


def fixed_actions(steps: int, seed: int = 42, n: int | None = None) -> np.ndarray:
    """A reproducible action sequence that moves the AV (speed fraction in [−0.2, 1], any turn)."""
    rng = np.random.default_rng(seed)
    shape = (steps, 2) if n is None else (steps, n, 2)
    a = rng.uniform(-1.0, 1.0, shape).astype(np.float32)
    a[..., 0] = 0.4 + 0.6 * a[..., 0]
    return a
