"""A smooth hand-held-like camera path inside a room's camera zone.

Position: a slow Lissajous curve over the central zone at eye height plus millimetre hand
jitter; orientation: a slow yaw sweep with wobble, a slight downward pitch, a little roll. The
rates are per frame, so that any number of frames moves like Replica (about 1-2 cm and under a
degree per frame).
"""

from __future__ import annotations

import numpy as np

from panotaichi.synth.room import Room


def _look(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N,) angles -> (N,3,3) camera-to-world rotations, OpenCV camera axes, world z up."""
    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=-1)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x, y = c * right + s * down, -s * right + c * down  # roll about the optical axis
    return np.stack([x, y, fwd], axis=-1)


def camera_path(rng: np.random.Generator, n: int, room: Room) -> np.ndarray:
    """(n,4,4) camera-to-world poses."""
    t = np.arange(n, dtype=np.float64)
    ph = rng.uniform(0, 2 * np.pi, size=12)
    zx, zy = room.camera_zone * 0.9
    w1, w2 = rng.uniform(0.018, 0.024), rng.uniform(0.022, 0.03)
    jitter = lambda k, a: a * (np.sin(0.23 * t + ph[k]) + 0.6 * np.sin(0.41 * t + ph[k + 1]))  # noqa: E731
    pos = np.stack(
        [
            zx * np.sin(w1 * t + ph[0]) + jitter(6, 0.002),
            zy * np.sin(w2 * t + ph[1]) + jitter(7, 0.002),
            1.35 + 0.12 * np.sin(0.013 * t + ph[2]) + jitter(8, 0.0015),
        ],
        axis=-1,
    )
    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    yaw = ph[3] + direction * 0.009 * t + 0.25 * np.sin(0.015 * t + ph[4]) + jitter(9, 0.0015)
    pitch = -0.22 + 0.08 * np.sin(0.02 * t + ph[5]) + jitter(10, 0.001)
    roll = 0.04 * np.sin(0.017 * t + ph[11]) + jitter(10, 0.001)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = _look(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    return poses
