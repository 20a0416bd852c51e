"""Camera pose helpers: quaternion -> rotation in torch (differentiable), constant-velocity prediction.

Quaternions are (qx, qy, qz, qw) as in geometry.py. Poses at interfaces are camera-to-world
(4,4) float64 numpy arrays.
"""

from __future__ import annotations

import numpy as np
import torch

from panotaichi.geometry import invert_pose, make_pose, quat_to_rotmat, rotmat_to_quat
from panotaichi.kernels.transform import rigid


def quat_to_rotmat_torch(q: torch.Tensor) -> torch.Tensor:
    """q (4,) (qx,qy,qz,qw), any length -> (3,3) rotation, differentiable."""
    x, y, z, w = q / q.norm()
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)]),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)]),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]),
        ]
    )


def world_to_camera(points: torch.Tensor, c2w: np.ndarray) -> torch.Tensor:
    """points (N,3) world -> (N,3) camera frame of the camera-to-world pose c2w (4,4)."""
    w2c = torch.as_tensor(invert_pose(c2w), dtype=points.dtype, device=points.device)
    return rigid(points, w2c[:3, :3], w2c[:3, 3])


def constant_velocity(prev: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Paper Eq. 8 in camera-centre + quaternion space: E_{t+1} = E_t + (E_t - E_{t-1}).

    prev, last: c2w (4,4) of frames t-1 and t -> predicted c2w of frame t+1.
    """
    q0, q1 = rotmat_to_quat(prev[:3, :3]), rotmat_to_quat(last[:3, :3])
    if np.dot(q0, q1) < 0:  # same hemisphere, else the difference is not the small motion
        q0 = -q0
    q = 2 * q1 - q0
    return make_pose(quat_to_rotmat(q), 2 * last[:3, 3] - prev[:3, 3])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix (3,3), degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
