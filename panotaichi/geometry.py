"""Rigid-body helpers in numpy and the TUM trajectory format, converted in one place.

Quaternions are (qx, qy, qz, qw), the TUM order, unit length, qw >= 0 on output.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from panotaichi.errors import InputError


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """q (...,4) as (qx,qy,qz,qw) -> (...,3,3) rotation matrices. q need not be unit length."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """R (...,3,3) -> (...,4) as (qx,qy,qz,qw), qw >= 0.

    Uses the eigenvector of the symmetric 4x4 (Bar-Itzhack) form, which stays accurate for
    rotations near 180 degrees where the trace formula loses precision.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        k = (
            np.array(
                [
                    [r[0, 0] - r[1, 1] - r[2, 2], r[1, 0] + r[0, 1], r[2, 0] + r[0, 2], r[2, 1] - r[1, 2]],
                    [r[1, 0] + r[0, 1], r[1, 1] - r[0, 0] - r[2, 2], r[2, 1] + r[1, 2], r[0, 2] - r[2, 0]],
                    [r[2, 0] + r[0, 2], r[2, 1] + r[1, 2], r[2, 2] - r[0, 0] - r[1, 1], r[1, 0] - r[0, 1]],
                    [r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], r[0, 0] + r[1, 1] + r[2, 2]],
                ]
            )
            / 3.0
        )
        vals, vecs = np.linalg.eigh(k)
        q = vecs[:, np.argmax(vals)]
        out[i] = q if q[3] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,3), (3,) -> (4,4)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (...,4,4) transform without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def is_valid_pose(T: np.ndarray, tol: float = 1e-3) -> bool:
    """Finite, bottom row (0,0,0,1), rotation block orthonormal with det +1 (within tol)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(T[3], [0, 0, 0, 1], atol=tol)
        and np.allclose(R @ R.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
    )


def write_tum_trajectory(path: str | Path, timestamps, poses) -> None:
    """Write camera-to-world poses (N,4,4) as TUM lines `t tx ty tz qx qy qz qw`."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    quats = rotmat_to_quat(poses[:, :3, :3]) if len(poses) else np.zeros((0, 4))
    with open(path, "w") as f:
        for t, T, q in zip(timestamps, poses, quats):
            x, y, z = T[:3, 3]
            f.write(f"{float(t):.6f} {x:.9f} {y:.9f} {z:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (timestamps (N,), camera-to-world poses (N,4,4)).

    Comment lines (#) and blank lines are skipped; a malformed line is an InputError.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("trajectory file not found", path)
    stamps, poses = [], []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise InputError(f"line {lineno}: not numbers: {line[:60]!r}", path) from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise InputError(f"line {lineno}: expected 8 finite numbers 't tx ty tz qx qy qz qw'", path)
        stamps.append(vals[0])
        poses.append(make_pose(quat_to_rotmat(np.array(vals[4:8])), np.array(vals[1:4])))
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)
