"""GaussianMap: growth by capacity doubling, the max bound, pruning, PLY and state_dict round trips."""

import numpy as np
import pytest
import torch

from panotaichi.errors import InputError
from panotaichi.kernels import render
from panotaichi.map import FIELDS, GaussianMap, MapFullError, load_ply, save_ply
from panotaichi.map.ply import SH_C0


def _random_gaussians(m, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(m, 3, generator=g) * torch.tensor([1.0, 0.8, 1.0]) + torch.tensor([-0.5, -0.4, 1.5])
    colors = torch.rand(m, 3, generator=g)
    radius = 0.01 + 0.03 * torch.rand(m, generator=g)
    opacity = 0.2 + 0.7 * torch.rand(m, generator=g)
    return means, colors, radius, opacity


def test_growth_doubles_capacity_and_keeps_values():
    gmap = GaussianMap(max_gaussians=10_000, initial_capacity=8)
    means, colors, radius, opacity = _random_gaussians(50)
    caps = []
    for i in range(0, 50, 5):
        gmap.add(means[i : i + 5], colors[i : i + 5], radius[i : i + 5], opacity[i : i + 5])
        caps.append(gmap.capacity)
    assert gmap.n == 50
    assert caps == sorted(caps) and set(caps) <= {8, 16, 32, 64}  # doubled, never one-per-frame
    a = gmap.activated()
    assert torch.allclose(a.means, means) and torch.allclose(a.colors, colors)
    assert torch.allclose(a.radius, radius, rtol=1e-5) and torch.allclose(a.opacity, opacity, atol=1e-6)
    # semantic values start as the optical ones (PanoSLAM's initialisation)
    assert torch.allclose(a.sem, colors) and torch.allclose(a.sem_radius, a.radius)
    assert torch.allclose(a.sem_opacity, a.opacity)
    assert all(p.is_leaf and p.requires_grad for p in gmap.semantic_params().values())


def test_param_leaves_write_into_the_map_and_snapshot_is_a_copy():
    gmap = GaussianMap(initial_capacity=4)
    gmap.add(*_random_gaussians(10))
    snap = gmap.snapshot()
    with torch.no_grad():
        gmap.param("means").add_(1.0)  # what an optimiser step does
    assert torch.allclose(gmap.activated().means, snap.means + 1.0)
    assert not torch.allclose(gmap.snapshot().means, snap.means)


def test_max_gaussians_is_a_clear_error():
    gmap = GaussianMap(max_gaussians=20, initial_capacity=4)
    gmap.add(*_random_gaussians(15))
    with pytest.raises(MapFullError, match="max_gaussians=20"):
        gmap.add(*_random_gaussians(6))
    assert gmap.n == 15  # nothing half-added


def test_keep_removes_rows_in_order():
    gmap = GaussianMap(initial_capacity=4)
    means, colors, radius, opacity = _random_gaussians(12)
    gmap.add(means, colors, radius, opacity)
    keep = torch.arange(12) % 3 != 0
    assert gmap.keep(keep) == 4
    assert gmap.n == 8 and torch.allclose(gmap.activated().means, means[keep])


def _render(gmap, size=(16, 12)):
    a = gmap.activated()
    K = torch.tensor([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]])
    with torch.no_grad():
        return render(a.means, a.colors, a.radius, a.opacity, a.sem, a.sem_radius, a.sem_opacity, K, *size)


def test_ply_roundtrip_renders_identically(tmp_path):
    gmap = GaussianMap()
    means, colors, radius, opacity = _random_gaussians(40)
    gmap.add(means, colors, radius, opacity, sem=torch.rand(40, 3), sem_radius=radius * 1.5, sem_opacity=0.3)
    path = tmp_path / "map.ply"
    save_ply(gmap, path)
    back = load_ply(path)
    assert back.n == 40
    for k in FIELDS:
        assert torch.allclose(back.param(k), gmap.param(k), atol=1e-6), k
    a, b = _render(gmap), _render(back)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-6)
    # the standard 3DGS properties carry the documented encodings
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    for name in ("x", "f_dc_0", "opacity", "scale_0", "rot_0", "sem_0", "sem_scale", "sem_opacity"):
        assert f"property float {name}\n" in header
    table = np.frombuffer(path.read_bytes()[len(header) + len("end_header\n") :], dtype="<f4").reshape(40, -1)
    assert np.allclose(table[:, 3], (colors[:, 0].numpy() - 0.5) / SH_C0, atol=1e-5)
    assert np.allclose(table[:, 7], np.log(radius.numpy()), atol=1e-5)


def test_ply_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply")
    with pytest.raises(InputError, match="bad.ply"):
        load_ply(bad)
    with pytest.raises(InputError, match="not found"):
        load_ply(tmp_path / "missing.ply")
    gmap = GaussianMap()
    gmap.add(*_random_gaussians(5))
    save_ply(gmap, tmp_path / "m.ply")
    data = (tmp_path / "m.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-10])
    with pytest.raises(InputError, match="truncated"):
        load_ply(tmp_path / "cut.ply")


def test_state_dict_roundtrip():
    gmap = GaussianMap(max_gaussians=100)
    gmap.add(*_random_gaussians(30))
    other = GaussianMap()
    other.load_state_dict(gmap.state_dict())
    assert other.n == 30 and other.max_gaussians == 100
    for k in FIELDS:
        assert torch.equal(other.param(k), gmap.param(k))
