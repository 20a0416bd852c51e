"""The torch.autograd.Function around the Taichi stage jobs (jobs.py), and its field table.

Forward and backward each run as one job on the Taichi owner thread (`backend.launch`), since
autograd may call backward from its own thread. Tensors reach the kernels contiguous, detached
and in the dtype of means_cam (float32, or float64 for gradcheck: a separate compiled set).

Centres reach `render` in the camera frame: transform.py's `rigid` puts them there, and its
backward carries their gradients on to the world centres and the pose.
"""

from __future__ import annotations

import torch

from panotaichi import backend
from panotaichi.kernels.config import F_ALPHA, F_C0, F_C2, F_DEPTH, NEAR, O_DC0, O_DC2, O_DOPACITY, O_DR2D, O_DU, O_DV
from panotaichi.kernels.config import KernelConfig
from panotaichi.kernels.footprint import k4_of
from panotaichi.kernels.jobs import backward_job, forward_job
from panotaichi.types import RenderOutput


def _k_grad(means, radius, g_out):
    """(3,3) dL/dK from the screen-space gradients (u = fx x/z + cx, r2d = (fx+fy)/2 r/z).

    means (N,3); radius (L,N); g_out (L,N,GOUT)."""
    z = means[:, 2]
    ok = z > NEAR
    iz = torch.where(ok, 1.0 / torch.where(ok, z, torch.ones_like(z)), torch.zeros_like(z))
    gu, gv = g_out[..., O_DU].sum(0), g_out[..., O_DV].sum(0)
    gr = (g_out[..., O_DR2D] * radius * iz).sum() * 0.5
    gk = torch.zeros(3, 3, dtype=means.dtype, device=means.device)
    gk[0, 0] = (gu * means[:, 0] * iz).sum() + gr
    gk[1, 1] = (gv * means[:, 1] * iz).sum() + gr
    gk[0, 2] = gu.sum()
    gk[1, 2] = gv.sum()
    return gk


# What each field of RenderOutput is: its layer, and its part of the forward state (FSTATE).
_FIELDS = (
    ("color", "color", slice(F_C0, F_C2 + 1)),
    ("depth", "color", F_DEPTH),
    ("alpha", "color", F_ALPHA),
    ("semantic", "semantic", slice(F_C0, F_C2 + 1)),
    ("semantic_alpha", "semantic", F_ALPHA),
)
_N_ARGS = 4  # _Render's inputs before the tensors: cfg, width, height, tiles


def _outputs(cfg: KernelConfig) -> list[tuple[str, int, slice | int]]:
    """(field, layer slot, state part) of the fields a call renders, in RenderOutput order; slot 0
    is the colour layer when it is rendered, the last slot the semantic layer."""
    slot, on = {"color": 0, "semantic": int(cfg.color)}, {"color": cfg.color, "semantic": cfg.semantic}
    return [(name, slot[layer], part) for name, layer, part in _FIELDS if on[layer]]


class _Render(torch.autograd.Function):
    """Inputs after ctx: cfg, width, height, the tile mask (or None), then the eight tensors of
    `render` (None allowed for a layer that is not rendered). Outputs: the rendered fields only
    (`_outputs`), in RenderOutput order."""

    @staticmethod
    def forward(ctx, cfg, width, height, tiles, means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K):
        k4 = k4_of(K)
        layers = ([(rgb, radius, opacity)] if cfg.color else []) + (
            [(sem, sem_radius, sem_opacity)] if cfg.semantic else []
        )
        dt = means.dtype

        def stack(i):  # (L,...) detached, contiguous, in the kernels' dtype; a view for L = 1
            parts = [lay[i].detach().to(dt) for lay in layers]
            return (parts[0][None] if len(parts) == 1 else torch.stack(parts)).contiguous()

        means_d = means.detach().contiguous()
        vals_l, radius_l, opac_l = stack(0), stack(1), stack(2)
        state, saved = backend.launch(forward_job, cfg, means_d, radius_l, opac_l, vals_l, k4, width, height, tiles)
        ctx.cfg, ctx.k4, ctx.size, ctx.saved = cfg, k4, (width, height), saved
        ctx.dtypes = [
            None if t is None else t.dtype for t in (means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K)
        ]
        ctx.save_for_backward(means_d, radius_l, state)
        return tuple(state[slot, ..., part].contiguous() for _, slot, part in _outputs(cfg))

    @staticmethod
    def backward(ctx, *grads):
        cfg = ctx.cfg
        means, radius_l, state = ctx.saved_tensors
        n_layers, height, width = state.shape[:3]
        g_vals = means.new_zeros(n_layers, height, width, 3)
        g_alpha = means.new_zeros(n_layers, height, width)
        g_depth = None
        for (name, slot, _), g in zip(_outputs(cfg), grads):
            g = g.to(means.dtype)
            if name == "depth":
                g_depth = g.contiguous()
            elif name.endswith("alpha"):
                g_alpha[slot] = g
            else:
                g_vals[slot] = g
        g_means, g_radius, g_out = backend.launch(
            backward_job,
            cfg,
            means,
            radius_l,
            ctx.k4,
            *ctx.size,
            ctx.saved,
            state,
            g_vals,
            g_depth,
            g_alpha,
        )
        g_v, g_opac = g_out[..., O_DC0 : O_DC2 + 1], g_out[..., O_DOPACITY]
        res = [None] * 8  # means, rgb, radius, opacity, sem, sem_radius, sem_opacity, K
        res[0] = g_means
        if cfg.color:
            res[1:4] = [g_v[0], g_radius[0], g_opac[0]]
        if cfg.semantic:
            res[4:7] = [g_v[-1], g_radius[-1], g_opac[-1]]
        need = ctx.needs_input_grad[_N_ARGS:]
        if need[7]:
            res[7] = _k_grad(means, radius_l, g_out)
        res = [r.to(d) if (r is not None and n) else None for r, d, n in zip(res, ctx.dtypes, need)]
        return (None,) * _N_ARGS + tuple(res)


def render_fields(cfg: KernelConfig, width: int, height: int, tiles, *tensors) -> RenderOutput:
    """_Render on checked inputs: tensors are `render`'s eight (means_cam ... K), tiles (T,) bool
    or None. The fields of a layer cfg does not render are None."""
    outs = _Render.apply(cfg, width, height, tiles, *tensors)
    rendered = {name: out for (name, _, _), out in zip(_outputs(cfg), outs)}
    return RenderOutput(*(rendered.get(name) for name in RenderOutput._fields))
