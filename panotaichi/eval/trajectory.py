"""Trajectory metrics: ATE RMSE after an SE(3) Umeyama alignment (no scale), and unaligned; the
step error (TUM's relative pose error over one frame); timestamps associated as TUM's tools (and
evo) do."""

from __future__ import annotations

import numpy as np


def associate(t_est: np.ndarray, t_ref: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Pair each estimated timestamp with the nearest reference timestamp within `max_diff`.

    t_est (N,), t_ref (M,) in the same unit. Returns index arrays (idx_est, idx_ref) of equal
    length, in the order of t_est. A reference stamp is used at most once: when several
    estimates pick it, the closest keeps it (so duplicated poses never inflate the count).
    max_diff = 0 asks for exact matches.
    """
    t_est = np.asarray(t_est, dtype=np.float64)
    t_ref = np.asarray(t_ref, dtype=np.float64)
    if len(t_est) == 0 or len(t_ref) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(t_ref, kind="stable")
    sorted_ref = t_ref[order]
    hi = np.clip(np.searchsorted(sorted_ref, t_est), 0, len(sorted_ref) - 1)
    lo = np.clip(hi - 1, 0, len(sorted_ref) - 1)
    pick = np.where(np.abs(sorted_ref[lo] - t_est) <= np.abs(sorted_ref[hi] - t_est), lo, hi)
    diff = np.abs(sorted_ref[pick] - t_est)
    cand = np.nonzero(diff <= max_diff)[0]
    # Closest first, then keep the first claim on each reference stamp.
    cand = cand[np.argsort(diff[cand], kind="stable")]
    _, first = np.unique(pick[cand], return_index=True)
    keep = np.sort(cand[first])
    return keep, order[pick[keep]]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (R, t, s) with dst ~ s R src + t (Umeyama 1991).

    src, dst (N,3). Without scale s = 1, which is the SE(3) (Horn) alignment ATE uses.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) == 0:
        raise ValueError(f"umeyama needs two (N,3) arrays of equal shape, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # reflection -> proper rotation
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(xs**2, 1))) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def ate_rmse(est_positions: np.ndarray, ref_positions: np.ndarray, align: bool = True) -> float:
    """Root mean square of the position error, in the unit of the inputs.

    est_positions, ref_positions (N,3), already associated. With `align`, est is first moved by
    the SE(3) that best fits it onto ref (what `evo_ape tum REF EST -a` does).
    """
    est = np.asarray(est_positions, dtype=np.float64)
    ref = np.asarray(ref_positions, dtype=np.float64)
    if align:
        R, t, _ = umeyama(est, ref)
        est = est @ R.T + t
    return float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))


def step_errors(poses_est: np.ndarray, poses_ref: np.ndarray) -> np.ndarray:
    """Translation error of each frame-to-frame motion, in the unit of the poses.

    poses (N,4,4) camera-to-world, associated. Step i compares the motion from pose i to i+1 in
    pose i's camera frame, est against ref (TUM's RPE with a delta of one), so it needs no
    alignment and a jump shows where it happens. Returns (N-1,).
    """
    est = np.asarray(poses_est, dtype=np.float64)
    ref = np.asarray(poses_ref, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"step_errors needs two (N,4,4) arrays of equal shape, got {est.shape} and {ref.shape}")
    d_est = np.linalg.inv(est[:-1]) @ est[1:]
    d_ref = np.linalg.inv(ref[:-1]) @ ref[1:]
    err = np.linalg.inv(d_ref) @ d_est
    return np.linalg.norm(err[:, :3, 3], axis=1)


def trajectory_errors(t_est, poses_est, t_ref, poses_ref, max_diff: float = 0.01) -> dict:
    """ATE of an estimated trajectory against a reference, associated by timestamp.

    poses (N,4,4) camera-to-world. Returns {"ate_rmse_cm", "ate_rmse_unaligned_cm", "pairs"},
    and with two pairs or more "step_error_max_cm" and "step_error_rmse_cm" (`step_errors` over
    consecutive pairs); ValueError when no timestamps match.
    """
    ie, ir = associate(t_est, t_ref, max_diff)
    if len(ie) == 0:
        raise ValueError(f"no estimated timestamp lies within {max_diff} of a reference timestamp")
    est, ref = np.asarray(poses_est)[ie], np.asarray(poses_ref)[ir]
    pe, pr = est[:, :3, 3], ref[:, :3, 3]
    out = {
        "ate_rmse_cm": 100.0 * ate_rmse(pe, pr, align=True),
        "ate_rmse_unaligned_cm": 100.0 * ate_rmse(pe, pr, align=False),
        "pairs": int(len(ie)),
    }
    if len(ie) >= 2:
        steps = 100.0 * step_errors(est, ref)
        out.update(step_error_max_cm=float(steps.max()), step_error_rmse_cm=float(np.sqrt(np.mean(steps**2))))
    return out
