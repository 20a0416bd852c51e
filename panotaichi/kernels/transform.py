"""Stage 0: the centres into the camera frame, p_cam = R p + t, forward and backward.

torch's (N,3) @ (3,3) runs the BLAS at an inner size of 3: the product and its backward through
autograd took 8-11 ms at 276k Gaussians on the CPU, these loops 5.7 (docs/PERFORMANCE.md).
`rigid` is the differentiable call; its pure-torch twin is `points @ R.T + t`, which the tests
check it against.

Backward: dL/dp = R^T g per Gaussian; dL/dR = sum_i g_i p_i^T and dL/dt = sum_i g_i (the pose's
gradient, which tracking needs) are summed on the CPU per chunk of consecutive Gaussians, one
chunk per task (tasks.py), and the chunks' partial sums added in torch: no atomics on 12 shared
values. A GPU sums them with torch, where 32 chunks would leave it idle.
"""

import functools

import taichi as ti
import torch

from panotaichi import backend
from panotaichi.kernels.config import BIN_CHUNKS
from panotaichi.kernels.tasks import chunk_range, spread, task_of

_REAL = {torch.float32: ti.f32, torch.float64: ti.f64}


@functools.lru_cache(maxsize=None)
def transform_kernels(dtype: torch.dtype):
    """(forward, points_grad, pose_grad) compiled for float32 or float64 points."""
    real = _REAL[dtype]
    v3arr = ti.types.ndarray(dtype=ti.types.vector(3, real), ndim=1)
    mat3, vec3 = ti.types.matrix(3, 3, real), ti.types.vector(3, real)
    sums = ti.types.ndarray(dtype=ti.types.matrix(3, 4, real), ndim=1)

    @ti.kernel
    def forward(points: v3arr, R: mat3, t: vec3, out: v3arr):  # points, out (N,3)
        for i in range(points.shape[0]):
            out[i] = R @ points[i] + t

    @ti.kernel
    def points_grad(grad: v3arr, R: mat3, g_points: v3arr):  # (N,3) dL/dp_cam -> out (N,3) dL/dp
        rot_t = R.transpose()
        for i in range(grad.shape[0]):
            g_points[i] = rot_t @ grad[i]

    @ti.kernel
    def pose_grad(
        grad: v3arr,  # (N,3) dL/dp_cam
        points: v3arr,  # (N,3)
        n_chunks: ti.i32,
        iterations: ti.i32,
        chunk: ti.i32,
        threads: ti.i32,  # tasks.spread over n_chunks
        partial: sums,  # out (n_chunks,) [dL/dR | dL/dt] of each chunk
    ):
        n = points.shape[0]
        for it in range(iterations):
            c = task_of(it, chunk, threads)
            lo, hi = chunk_range(c, n, n_chunks)
            acc = ti.Matrix.zero(real, 3, 4)
            for i in range(lo, hi):
                g, p = grad[i], points[i]
                acc += ti.Matrix.cols([g * p[0], g * p[1], g * p[2], g])
            if c < n_chunks:
                partial[c] = acc

    return forward, points_grad, pose_grad


def _forward_job(points, R: list, t: list):
    """R (3,3), t (3,) as nested lists: the kernels take them by value."""
    out = torch.empty_like(points)
    if points.shape[0]:
        transform_kernels(points.dtype)[0](points, ti.Matrix(R), ti.Vector(t), out)
    return out


def _backward_job(grad, points, R: list, want_points: bool, want_pose: bool):
    """(dL/dp (N,3) or None, [dL/dR | dL/dt] (3,4) or None)."""
    _, points_grad, pose_grad = transform_kernels(points.dtype)
    g_points, pose = None, None
    if want_points:
        g_points = torch.empty_like(points)
        if points.shape[0]:
            points_grad(grad, ti.Matrix(R), g_points)
    if want_pose and backend.info().arch != "cpu":
        pose = torch.cat([grad.T @ points, grad.sum(0)[:, None]], 1)
    elif want_pose:
        threads = backend.info().threads
        partial = points.new_zeros(BIN_CHUNKS, 3, 4)
        if points.shape[0]:
            pose_grad(grad, points, BIN_CHUNKS, *spread(BIN_CHUNKS, threads), threads, partial)
        pose = partial.sum(0)
    return g_points, pose


class _Rigid(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, R, t):
        p = points.detach().contiguous()
        ctx.rot = R.detach().double().tolist()
        ctx.like = [(x.device, x.dtype) for x in (R, t)]
        ctx.save_for_backward(p)
        return backend.launch(_forward_job, p, ctx.rot, t.detach().double().tolist())

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        (p,) = ctx.saved_tensors
        want_points, want_r, want_t = ctx.needs_input_grad
        g_points, pose = backend.launch(
            _backward_job, grad.to(p.dtype).contiguous(), p, ctx.rot, want_points, want_r or want_t
        )
        return (
            g_points,
            pose[:, :3].to(*ctx.like[0]) if want_r else None,
            pose[:, 3].to(*ctx.like[1]) if want_t else None,
        )


def rigid(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """points (N,3) float32 or float64, R (3,3), t (3,) -> (N,3) R p + t; differentiable in all
    three (the pose's gradient summed over the points)."""
    shapes = (tuple(points.shape), tuple(R.shape), tuple(t.shape))
    if points.dim() != 2 or shapes[0][1:] != (3,) or shapes[1:] != ((3, 3), (3,)):
        raise ValueError(f"rigid: points (N,3), R (3,3), t (3,), not {shapes}")
    return _Rigid.apply(points, R, t)
