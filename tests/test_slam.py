"""SLAM core: initialisation rule, pose helpers, densification mask, keyframe overlap, tracking
recovery of a perturbed pose, a short synthetic run, ground-truth poses, checkpoints."""

import io
import threading

import numpy as np
import pytest
import torch

from panotaichi.config import Config, ReaderConfig, SynthConfig, TrackingConfig, apply_overrides
from panotaichi.errors import InputError
from panotaichi.eval.trajectory import ate_rmse
from panotaichi.geometry import make_pose, quat_to_rotmat
from panotaichi.io import open_scene
from panotaichi.slam import SlamCore
from panotaichi.slam.densify import densify_mask, gaussians_from_pixels
from panotaichi.map import GaussianMap
from panotaichi.slam.keyframes import Keyframes, View, view_of
from panotaichi.slam.mapping import prune_mask
from panotaichi.slam.pose import constant_velocity, quat_to_rotmat_torch, rotation_angle_deg
from panotaichi.map.render import render_snapshot
from panotaichi.slam.tracking import downsampled, near_view, track_frame
from panotaichi.slam.pose import world_to_camera
from panotaichi.synth.generate import synth_scene
from panotaichi.types import Frame, Intrinsics, RenderOutput


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """A procedural room, 12 frames at 128x96, from the synth room's generator."""
    out = tmp_path_factory.mktemp("synth") / "room"
    return synth_scene(out, SynthConfig(seed=3, frames=12, size="128x96"), progress=False)


@pytest.fixture(scope="module")
def frames(scene_dir):
    scene = open_scene(scene_dir, ReaderConfig(prefetch=0))
    return scene.intrinsics, list(scene)


def _fast(**sections):
    """A config with the iteration budget of the tests (changes per section)."""
    return apply_overrides(Config(), sections)


def _tiny_frame(depth, intr, index=0, pose=None):
    h, w = depth.shape
    color = (np.arange(h * w * 3).reshape(h, w, 3) % 251).astype(np.uint8)
    return Frame(
        index=index,
        frame_id=index,
        timestamp=float(index),
        name=f"frame{index:06d}",
        color=color,
        depth=depth.astype(np.float32),
        intrinsics=intr,
        pose_gt=pose,
    )


def test_initialisation_follows_the_paper_rule():
    intr = Intrinsics(fx=20.0, fy=22.0, cx=3.5, cy=2.5, width=8, height=6)
    depth = np.full((6, 8), 2.0, np.float32)
    depth[1, 2] = 0.0  # invalid pixels get no Gaussian
    depth[4, 5] = 3.0
    pose = make_pose(quat_to_rotmat(np.array([0.1, -0.2, 0.05, 1.0])), np.array([0.5, -1.0, 2.0]))
    frame = _tiny_frame(depth, intr, pose=pose)
    core = SlamCore(Config(), intr)
    r = core.track(frame)
    assert np.allclose(r.pose, pose) and r.iterations == 0  # frame 0 sits at its ground-truth pose
    g = core.gmap.snapshot()
    assert core.gmap.n == 47
    f = 0.5 * (intr.fx + intr.fy)
    valid = depth > 0
    rows, cols = np.nonzero(valid)
    z = depth[valid]
    cam = np.stack([(cols - intr.cx) / intr.fx * z, (rows - intr.cy) / intr.fy * z, z], 1)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    assert np.allclose(g.means.numpy(), world, atol=1e-5)
    assert np.allclose(g.radius.numpy(), z / f, rtol=1e-5) and torch.allclose(g.sem_radius, g.radius)
    assert np.allclose(g.colors.numpy(), frame.color[valid] / 255.0, atol=1e-6) and torch.equal(g.sem, g.colors)
    assert torch.allclose(g.opacity, torch.full_like(g.opacity, 0.5)) and torch.equal(g.sem_opacity, g.opacity)
    # subsampled: every 2nd pixel in each axis, each Gaussian covering 2 pixels
    means, colors, radius = gaussians_from_pixels(
        view_of(frame, pose, "cpu").color,
        torch.from_numpy(depth),
        torch.ones(6, 8, dtype=torch.bool),
        pose,
        intr,
        step=2,
    )
    assert means.shape[0] == 12 and torch.allclose(radius, torch.full((12,), 2 * 2.0 / f))


def test_pose_helpers():
    q = np.array([0.3, -0.1, 0.2, 0.9])
    assert np.allclose(quat_to_rotmat_torch(torch.tensor(q)).numpy(), quat_to_rotmat(q), atol=1e-12)
    step = make_pose(quat_to_rotmat(np.array([0.0, 0.01, 0.0, 1.0])), np.array([0.02, 0.0, 0.01]))
    a = make_pose(quat_to_rotmat(np.array([0.1, 0.2, 0.0, 1.0])), np.array([1.0, 2.0, 0.5]))
    b = a @ step
    pred = constant_velocity(a, b)
    assert np.allclose(pred[:3, 3], 2 * b[:3, 3] - a[:3, 3])  # camera centres extrapolate linearly
    assert rotation_angle_deg(pred[:3, :3].T @ (b @ step)[:3, :3]) < 0.01  # and so does the rotation
    # quaternions of opposite sign are the same rotation: no 180-degree flip
    assert rotation_angle_deg(constant_velocity(b, b)[:3, :3].T @ b[:3, :3]) < 1e-6


def test_densify_mask_cases():
    h, w = 4, 5
    depth = torch.full((h, w), 2.0)
    depth[0, 0] = 0.0  # no measurement: never densified
    rendered = torch.full((h, w), 2.0)
    rendered[1, 1] = 2.001  # small errors set the median
    rendered[2, 3] = 3.0  # behind the measurement by far more than 50 x median
    rendered[3, 4] = 1.0  # in front by as much: an occluder in the map, not a hole
    alpha = torch.ones(h, w)
    alpha[0, 0] = alpha[0, 1] = 0.2  # (0,0) has no depth
    sem_alpha = torch.ones(h, w)
    sem_alpha[3, 0] = 0.4
    rendered = rendered + 1e-4 * torch.arange(h * w).reshape(h, w)  # nonzero median error
    out = RenderOutput(torch.zeros(h, w, 3), rendered, alpha, torch.zeros(h, w, 3), sem_alpha)
    mask = densify_mask(out, depth, Config().densify)
    expected = torch.zeros(h, w, dtype=torch.bool)
    expected[0, 1] = expected[3, 0] = expected[2, 3] = True
    assert torch.equal(mask, expected)
    # no semantic layer rendered: only the colour silhouette and depth count
    mask = densify_mask(out._replace(semantic=None, semantic_alpha=None), depth, Config().densify)
    expected[3, 0] = False
    assert torch.equal(mask, expected)


def test_densification_adds_only_where_the_mask_says(frames):
    intr, fs = frames
    core = SlamCore(_fast(mapping={"iterations": 5}), intr)
    core.track(fs[0])
    core.map(fs[0], fs[0].pose_gt)
    view = view_of(fs[0], fs[0].pose_gt, "cpu")
    hole = torch.zeros_like(view.depth, dtype=torch.bool)
    hole[30:60, 40:90] = True

    def pixels(means):  # (M,3) world -> (M,) row, (M,) col of the nearest pixel in the view
        cam = (means - torch.tensor(view.c2w[:3, 3], dtype=torch.float32)) @ torch.tensor(
            view.c2w[:3, :3], dtype=torch.float32
        )
        u = torch.round(cam[:, 0] / cam[:, 2] * intr.fx + intr.cx).long().clamp(0, intr.width - 1)
        v = torch.round(cam[:, 1] / cam[:, 2] * intr.fy + intr.cy).long().clamp(0, intr.height - 1)
        return v, u

    with core.gmap.lock:
        # remove what the map has behind a block of the image: a part of the scene not seen yet
        core.gmap.keep(~hole[pixels(core.gmap.snapshot().means)])
        core._snapshot = core.gmap.snapshot()
        before = core.gmap.n
        out = core.render(view.c2w)
        mask = densify_mask(out, view.depth, core.cfg.densify)
        added = core._densify(view)
    assert added == int(mask.sum()) and core.gmap.n == before + added
    inner = torch.zeros_like(hole)
    inner[34:56, 44:86] = True  # the block less the reach of the Gaussians around it
    assert bool(mask[inner].all()) and mask[~hole].float().mean() < 0.02
    # the new Gaussians sit on the masked pixels
    v, u = pixels(core.gmap.snapshot().means[before:])
    assert bool(mask[v, u].all())


@pytest.mark.parametrize("panoptic", [True, False])
def test_semantic_holes_densify_only_with_the_panoptic_stages(frames, panoptic):
    intr, fs = frames
    core = SlamCore(_fast(mapping={"iterations": 5}, panoptic={"enabled": panoptic}), intr)
    core.track(fs[0])
    core.map(fs[0], fs[0].pose_gt)
    view = view_of(fs[0], fs[0].pose_gt, "cpu")
    with core.gmap.lock, torch.no_grad():
        core.gmap.param("sem_opacity_logit")[:] = -10.0  # the semantic layer transparent
        added = core._densify(view)
        optical = densify_mask(core.render(view.c2w, layers="color"), view.depth, core.cfg.densify)
    assert int(optical.sum()) < 0.02 * optical.numel()  # the optical layer has no holes
    if panoptic:
        assert added == int((view.depth > 0).sum())  # everywhere the frame has depth
    else:
        assert added == int(optical.sum())


def test_prune_mask_drops_transparent_and_oversized():
    gmap = GaussianMap()
    radius = torch.tensor([0.01, 0.01, 0.5, 0.02])
    opacity = torch.tensor([0.9, 0.004, 0.9, 0.006])
    gmap.add(torch.zeros(4, 3), torch.zeros(4, 3), radius, opacity)
    keep = prune_mask(gmap, Config().mapping, max_radius=0.1)
    assert keep.tolist() == [True, False, False, True]


def test_keyframe_overlap_ranking():
    intr = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48)
    frame = _tiny_frame(np.full((48, 64), 3.0, np.float32), intr)
    kfs = Keyframes(intr, samples=2000)

    def view_at(yaw_deg, x=0.0):
        a = np.radians(yaw_deg)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        return view_of(frame, make_pose(R, np.array([x, 0.0, 0.0])), "cpu")

    far, same, near, mid = view_at(180.0), view_at(0.0, 0.01), view_at(20.0), view_at(40.0)
    for v in (far, mid, same, near):
        kfs.add(v)
    ranked = kfs.ranked(view_at(0.0))
    assert [kf for _, kf in ranked] == [same, near, mid]  # the one looking away has no overlap
    assert ranked[0][0] > 0.95 and ranked[1][0] > ranked[2][0] > 0
    window = kfs.window(view_at(0.0), 3)  # current + best + the last keyframe added
    assert window[1:] == [same, near] and len(kfs.window(view_at(0.0), 2)) == 2


def test_tracking_recovers_a_perturbed_pose(frames):
    intr, fs = frames
    core = SlamCore(_fast(mapping={"iterations": 30}), intr)
    core.track(fs[0])
    core.map(fs[0], fs[0].pose_gt)
    start = fs[0].pose_gt
    truth = start @ make_pose(quat_to_rotmat(np.array([0.003, -0.006, 0.002, 1.0])), np.array([0.015, -0.01, 0.012]))
    # the observation is the map's own render at the true pose (normalised by the silhouette, as
    # the tracking loss compares it), so the loss is 0 exactly there
    out = core.render(truth, layers="color")
    seen = out.alpha > 0.99
    obs = View(
        fs[0],
        out.color / out.alpha[..., None],
        torch.where(seen, out.depth / out.alpha, torch.zeros_like(out.depth)),
        truth,
    )
    pose, loss, iterations = track_frame(
        core._snapshot, obs, start, intr, TrackingConfig(iterations=100, coarse_iterations=40)
    )
    assert (
        np.linalg.norm(start[:3, 3] - truth[:3, 3]) > 0.02 and rotation_angle_deg(start[:3, :3].T @ truth[:3, :3]) > 0.7
    )
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.002
    assert rotation_angle_deg(pose[:3, :3].T @ truth[:3, :3]) < 0.1


def test_near_view_renders_what_the_whole_map_renders(frames):
    """Tracking renders only the Gaussians near the predicted view: at that pose and at poses a
    tracking correction away, the subset's render equals the whole map's; Gaussians behind and
    beside the camera were there to be dropped."""
    intr, fs = frames
    core = SlamCore(_fast(mapping={"iterations": 5}), intr)
    for f in fs[:6:5]:  # frames 0 and 5: the map spreads beyond either view
        core.track(f)
        core.map(f, f.pose_gt)
    snap = core._snapshot
    start = fs[0].pose_gt @ make_pose(quat_to_rotmat(np.array([0.0, 0.6, 0.0, 1.0])), np.zeros(3))
    base = world_to_camera(snap.means, start)
    sub, sub_base = near_view(snap, base, intr, 0.1)
    assert 0 < sub_base.shape[0] < base.shape[0]
    assert bool((base[:, 2] < 0).any())  # some of the map is behind this camera
    for moved in (np.zeros(3), np.array([0.02, -0.015, 0.01])):
        R = torch.as_tensor(quat_to_rotmat(np.array([0.004, -0.003, 0.002, 1.0])), dtype=torch.float32)
        t = torch.as_tensor(moved, dtype=torch.float32)
        full = render_snapshot(snap, base @ R.T + t, intr)
        part = render_snapshot(sub, sub_base @ R.T + t, intr)
        assert float(full.alpha.mean()) > 0.2  # the view sees the map (a third of it)
        for a, b in zip(full[:3], part[:3]):
            assert torch.allclose(a, b, atol=1e-6)
    # no margin: exactly the Gaussians the kernels would draw at this pose
    tight, tight_base = near_view(snap, base, intr, 0.0)
    assert 0 < tight_base.shape[0] < sub_base.shape[0]
    full, part = render_snapshot(snap, base, intr), render_snapshot(tight, tight_base, intr)
    for a, b in zip(full[:3], part[:3]):
        assert torch.equal(a, b)


def test_downsampled_view_keeps_the_camera():
    intr = Intrinsics(fx=40.0, fy=44.0, cx=20.0, cy=14.5, width=41, height=30)
    depth = np.full((30, 41), 2.0, np.float32)
    depth[0, 0] = 0.0  # one invalid pixel voids its whole block
    depth[2:4, 2:4] = 4.0
    frame = _tiny_frame(depth, intr)
    small, sintr = downsampled(view_of(frame, np.eye(4), "cpu"), intr, 2)
    assert (sintr.width, sintr.height) == (20, 15) and small.depth.shape == (15, 20)
    assert small.depth[0, 0] == 0 and small.depth[1, 1] == 4.0 and small.depth[0, 1] == 2.0
    assert torch.allclose(small.color[3, 4], view_of(frame, np.eye(4), "cpu").color[6:8, 8:10].mean((0, 1)))
    # a point projects to the same place in both images (pixel centres at integer coordinates)
    x = np.array([0.3, -0.2, 2.0])
    u, v = intr.fx * x[0] / x[2] + intr.cx, intr.fy * x[1] / x[2] + intr.cy
    us, vs = sintr.fx * x[0] / x[2] + sintr.cx, sintr.fy * x[1] / x[2] + sintr.cy
    assert np.allclose([(us + 0.5) * 2 - 0.5, (vs + 0.5) * 2 - 0.5], [u, v])


def _run(core, fs):
    poses = []
    for f in fs:
        r = core.track(f)
        m = core.map(f, r.pose)
        assert m.n_gaussians == core.gmap.n and m.window[0][0] is f
        poses.append(r.pose)
    return np.array(poses)


def test_short_run_keeps_ate_small(frames):
    intr, fs = frames
    core = SlamCore(_fast(mapping={"iterations": 15}, tracking={"iterations": 40}), intr)
    est = _run(core, fs)
    gt = np.array([f.pose_gt for f in fs])
    ate = ate_rmse(est[:, :3, 3], gt[:, :3, 3])
    still = ate_rmse(np.repeat(gt[:1, :3, 3], len(fs), 0), gt[:, :3, 3])  # a tracker that never moves
    assert still > 0.03  # the camera moves enough for a broken tracker to fail the bound below
    assert ate < 0.01, f"ATE {100 * ate:.2f} cm"


def test_mapping_every_nth_frame_and_every_keyframe(frames):
    intr, fs = frames
    cfg = _fast(mapping={"iterations": 3, "every": 3, "keyframe_every": 4}, tracking={"use_gt_poses": True})
    core = SlamCore(cfg, intr)
    mapped = []
    for f in fs[:9]:
        core.track(f)
        before = (core.gmap.n, core._snapshot)
        m = core.map(f, f.pose_gt)
        if m.iterations:
            mapped.append(f.index)
            assert m.window[0][0] is f
        else:  # tracked only: the map, its snapshot and the keyframes untouched, nothing to lift
            assert (m.window, m.replay, m.added, m.is_keyframe) == ([], [], 0, False)
            assert core.gmap.n == before[0] and core._snapshot is before[1]
    assert mapped == [0, 3, 4, 6, 8]
    assert [v.frame.index for v in core.keyframes.views] == [0, 4, 8]


def test_gt_poses_and_checkpoint_roundtrip(frames):
    intr, fs = frames
    cfg = _fast(mapping={"iterations": 5}, tracking={"iterations": 10, "use_gt_poses": True})
    core = SlamCore(cfg, intr)
    est = _run(core, fs[:6])
    assert np.allclose(est, np.array([f.pose_gt for f in fs[:6]]))
    buf = io.BytesIO()
    torch.save(core.state_dict(), buf)
    buf.seek(0)
    other = SlamCore(cfg, intr)
    other.load_state_dict(torch.load(buf, weights_only=True))
    assert other.gmap.n == core.gmap.n and len(other.keyframes) == len(core.keyframes) == 2
    a, b = core.render(fs[5].pose_gt), other.render(fs[5].pose_gt)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    # both continue identically (same keyframes, velocity, random draws)
    ra, rb = core.map(fs[6], fs[6].pose_gt), other.map(fs[6], fs[6].pose_gt)
    assert ra.n_gaussians == rb.n_gaussians and ra.loss == pytest.approx(rb.loss, rel=1e-4)
    with pytest.raises(InputError, match="no ground-truth pose"):
        core.track(fs[7].with_(pose_gt=None))


def test_track_runs_beside_map_on_a_consistent_snapshot(frames):
    intr, fs = frames
    core = SlamCore(_fast(mapping={"iterations": 10}, tracking={"iterations": 15}), intr)
    r0 = core.track(fs[0])
    errors = []

    def mapper():
        try:
            core.map(fs[0], r0.pose)
        except Exception as e:  # surfaced below
            errors.append(e)

    t = threading.Thread(target=mapper)
    t.start()
    r1 = core.track(fs[1])  # reads the snapshot taken at initialisation while mapping changes the map
    t.join()
    assert not errors and np.isfinite(r1.pose).all() and r1.iterations > 0
    assert core._snapshot.means.shape[0] == core.gmap.n


def test_masked_l1_against_a_plain_loop():
    """Mean (and sum) of per-pixel L1 over the mask, channels added; values outside the mask,
    an inf among them, take no part; an empty mask gives 0."""
    from panotaichi.slam.losses import masked_l1

    g = torch.Generator().manual_seed(4)
    pred, target = torch.rand(5, 7, 3, generator=g), torch.rand(5, 7, 3, generator=g)
    mask = torch.rand(5, 7, generator=g) > 0.4
    pred[~mask] = float("inf")
    want = [float((pred[r, c] - target[r, c]).abs().sum()) for r in range(5) for c in range(7) if mask[r, c]]
    assert float(masked_l1(pred, target, mask, reduce="sum")) == pytest.approx(sum(want))
    assert float(masked_l1(pred, target, mask)) == pytest.approx(sum(want) / len(want))
    assert float(masked_l1(pred[..., 0], target[..., 0], mask)) == pytest.approx(
        float((pred[..., 0] - target[..., 0]).abs()[mask].mean())
    )
    assert float(masked_l1(pred, target, torch.zeros_like(mask))) == 0.0


def test_training_ssim_against_its_definition_and_the_kept_target():
    """The mapping SSIM (zero padding, every pixel's window) equals explicit Gaussian-weighted
    statistics of each 11x11 window; with the target's moments kept (View.ssim_target) the value
    and the gradient are the same to the bit."""
    from panotaichi.slam.losses import ssim, ssim_target

    g = torch.Generator().manual_seed(6)
    b = torch.rand(13, 15, 3, generator=g)
    a = (b + 0.2 * torch.rand(13, 15, 3, generator=g)).clamp(0, 1).requires_grad_(True)
    w1 = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5**2))
    w = np.outer(w1, w1) / np.outer(w1, w1).sum()
    x, y = (np.pad(t.detach().double().numpy(), ((5, 5), (5, 5), (0, 0))) for t in (a, b))
    vals = []
    for i in range(13):
        for j in range(15):
            for c in range(3):
                p, q = x[i : i + 11, j : j + 11, c], y[i : i + 11, j : j + 11, c]
                mp, mq = (w * p).sum(), (w * q).sum()
                vp, vq, cov = (w * p * p).sum() - mp**2, (w * q * q).sum() - mq**2, (w * p * q).sum() - mp * mq
                vals.append((2 * mp * mq + 1e-4) * (2 * cov + 9e-4) / ((mp**2 + mq**2 + 1e-4) * (vp + vq + 9e-4)))
    plain = ssim(a, b)
    assert float(plain) == pytest.approx(np.mean(vals), abs=1e-5)
    (grad_plain,) = torch.autograd.grad(plain, a)
    view = View(None, b, torch.ones(13, 15), np.eye(4))
    kept = ssim(a, b, target=view.ssim_target())
    assert view.ssim_target() is view.ssim_target()  # computed once
    (grad_kept,) = torch.autograd.grad(kept, a)
    assert float(kept) == float(plain) and torch.equal(grad_kept, grad_plain)
    assert torch.equal(view.ssim_target(), ssim_target(b))


def test_training_ssim_gradient_against_autograd_of_a_direct_ssim():
    """SSIM's closed-form backward equals float64 autograd through an independent SSIM (a 2-D
    convolution with the 11x11 window), on a rendering that strays outside [0, 1] and is
    anti-correlated with the target in places (A2 < 0), and passes gradcheck."""
    from panotaichi.slam.losses import ssim

    g = torch.Generator().manual_seed(7)
    b = torch.rand(17, 23, 3, generator=g, dtype=torch.float64)
    a = (1.2 - b + 0.3 * torch.rand(17, 23, 3, generator=g, dtype=torch.float64) - 0.2).requires_grad_(True)
    w1 = torch.exp(-((torch.arange(11, dtype=torch.float64) - 5) ** 2) / (2 * 1.5**2))
    window = (torch.outer(w1, w1) / torch.outer(w1, w1).sum()).expand(3, 1, 11, 11)

    def direct(x, y):
        x, y = x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None]
        blur = lambda t: torch.nn.functional.conv2d(t, window, padding=5, groups=3)  # noqa: E731
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        num = (2 * mx * my + 1e-4) * (2 * sxy + 9e-4)
        return (num / ((mx * mx + my * my + 1e-4) * (sxx + syy + 9e-4))).mean()

    want = direct(a, b)
    (want_grad,) = torch.autograd.grad(want, a)
    got = ssim(a, b)
    (got_grad,) = torch.autograd.grad(got, a)
    assert float(got) == pytest.approx(float(want), abs=1e-12)
    assert torch.allclose(got_grad, want_grad, rtol=1e-9, atol=1e-14)
    small = a.detach()[:9, :12].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: ssim(t, b[:9, :12]), (small,))
