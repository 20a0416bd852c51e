"""The shared words: config overrides, geometry, TUM trajectories, the backend owner thread."""

import threading

import numpy as np
import pytest

from panotaichi import backend
from panotaichi.config import Config, apply_overrides, load_config, parse_set, save_config
from panotaichi.errors import ConfigError, InputError
from panotaichi.geometry import (
    invert_pose,
    is_valid_pose,
    make_pose,
    quat_to_rotmat,
    read_tum_trajectory,
    rotmat_to_quat,
    write_tum_trajectory,
)
from panotaichi.types import Intrinsics


def test_config_overrides_and_roundtrip(tmp_path):
    cfg = apply_overrides(Config(), parse_set(["tracking.iterations=7", "pipeline.sequential=true"]))
    assert cfg.tracking.iterations == 7 and cfg.pipeline.sequential is True
    save_config(cfg, tmp_path / "c.toml")
    assert load_config(tmp_path / "c.toml") == cfg
    assert load_config(preset="tum").tracking.iterations == 200


@pytest.mark.parametrize(
    "item,msg",
    [
        ("nosuch.x=1", "unknown section"),
        ("tracking.nope=1", "unknown option"),
        ("tracking.iterations=abc", "expected int"),
        ("tracking", "section.field"),
    ],
)
def test_config_errors(item, msg):
    with pytest.raises(ConfigError, match=msg):
        apply_overrides(Config(), parse_set([item]))


def test_quaternion_roundtrip_including_near_pi():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q[:5] = [[1, 0, 0, 1e-9], [0, 1, 0, 0], [0, 0, 1, 0], [1, 1, 0, 0], [0, 0, 0, 1]]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, 3:4] + 1e-30)
    R = quat_to_rotmat(q)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-9)


def test_tum_roundtrip_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    poses = [make_pose(quat_to_rotmat(rng.normal(size=4)), rng.normal(size=3)) for _ in range(5)]
    write_tum_trajectory(tmp_path / "t.txt", np.arange(5) * 0.5, poses)
    t, P = read_tum_trajectory(tmp_path / "t.txt")
    assert np.allclose(t, np.arange(5) * 0.5) and np.allclose(P, poses, atol=1e-8)
    assert all(is_valid_pose(p) for p in P)
    assert np.allclose(invert_pose(P[0]) @ P[0], np.eye(4), atol=1e-12)
    (tmp_path / "bad.txt").write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(InputError, match="bad.txt.*line 1"):
        read_tum_trajectory(tmp_path / "bad.txt")


def test_intrinsics_resize_keeps_pixel_centre_convention():
    k = Intrinsics(600, 600, 599.5, 339.5, 1200, 680)
    h = k.resized(600, 340)
    assert (h.fx, h.cx, h.cy) == (300, 299.5, 169.5)  # the image centre stays the centre


def test_backend_launch_from_other_thread_runs_on_owner():
    seen = []
    out = []
    t = threading.Thread(
        target=lambda: out.append(backend.launch(lambda: seen.append(threading.current_thread().name) or 5))
    )
    t.start()
    t.join()
    assert out == [5] and seen == ["taichi-owner"]
    with pytest.raises(ZeroDivisionError):
        backend.launch(lambda: 1 / 0)


def test_taichi_workers_pinned_one_per_core():
    """On a CPU with two or more cores, init pins Taichi's worker threads (affinity.py): exactly
    `threads` threads of this process are then bound to one core each, all different."""
    import os

    from panotaichi import affinity

    info = backend.info()
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    if info.arch != "cpu" or len(cpus) < 2 or info.threads < 2:
        pytest.skip("pinning needs the CPU backend on two or more cores")
    assert info.pinned and "pinned" in info.device
    single = [os.sched_getaffinity(t) for t in affinity.thread_ids()]
    single = [next(iter(m)) for m in single if len(m) == 1]
    assert len(single) == info.threads
    assert len(set(single)) == min(info.threads, len(cpus))


def test_auto_arch_starts_without_a_display():
    """auto probes CUDA only: Taichi's own ti.gpu probe (OpenGL/GLES) segfaults on display-less
    machines with Mesa's libraries, and Mesa's software Vulkan must not win over the CPU.
    A fresh process, as the backend starts once."""
    import subprocess
    import sys

    code = "from panotaichi import backend; print(backend.init('auto').arch)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] in ("cpu", "cuda")
