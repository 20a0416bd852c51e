"""Stage 1 (projection) against the dense twin's: the records of the Gaussians in front of the
near plane hold the screen centre, depth and screen radius of reference.project_dense, and the
others get no tiles."""

import pytest
import torch

from panotaichi import backend
from panotaichi.kernels.config import G_OPACITY, G_R2D, G_U, G_V, G_Z, NEAR, KernelConfig
from panotaichi.kernels.jobs import project_and_bin
from panotaichi.kernels.reference import project_dense
from tests.helpers.kernel_scenes import PATHS, make_scene


@pytest.mark.parametrize("gpu", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_records_match_the_twin(gpu, dtype):
    tensors, K = make_scene(500, seed=12, z=(-0.5, 4.0), dtype=dtype)
    means, rgb, radius, opacity, sem, sem_radius, sem_opacity = tensors
    means[:5, 2] = torch.tensor([NEAR, NEAR * 1.01, 0.0, -NEAR, 1.5 * NEAR], dtype=dtype)  # at the near plane
    cfg = KernelConfig(gpu=gpu, dtype="f32" if dtype == torch.float32 else "f64")
    k4 = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    layers = [(radius, opacity), (sem_radius, sem_opacity)]
    stack = [torch.stack(t).contiguous() for t in ((radius, sem_radius), (opacity, sem_opacity), (rgb, sem))]
    gdata, rect, _, _ = backend.launch(project_and_bin, cfg, means.contiguous(), *stack, k4, 37, 27)
    idx, u, v, z, f = project_dense(means, K)
    tol = {"rtol": 1e-5, "atol": 1e-4} if dtype == torch.float32 else {"rtol": 1e-12, "atol": 1e-10}
    for slot, (r, o) in enumerate(layers):
        rec = gdata[slot, idx]
        for part, want in ((G_U, u), (G_V, v), (G_Z, z), (G_R2D, f * r[idx] / z), (G_OPACITY, o[idx])):
            torch.testing.assert_close(rec[:, part], want, **tol)
    behind = means[:, 2] <= NEAR
    assert 0 < int(behind.sum()) < means.shape[0] - 100
    assert bool((rect[behind] == 0).all())  # an empty tile rectangle
