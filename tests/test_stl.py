"""STL: the Taichi voxel hash against numpy, and label agreement across overlapping views."""

import numpy as np
import pytest
import torch

from panotaichi.config import STLConfig
from panotaichi.stl import EMPTY, KeyTable, SpatialTemporalLifting, VoteTable, majority_vote, voxel_keys
from panotaichi.types import Category, Frame, Intrinsics, PanopticLabels, Segment


def _check_table(table: KeyTable, keys: np.ndarray, slots: np.ndarray) -> None:
    tab = table.table.numpy()
    valid = keys != EMPTY
    assert (slots[~valid] == -1).all()
    assert (tab[slots[valid]] == keys[valid]).all()  # every key found in its slot
    stored = tab[tab != EMPTY]
    assert len(stored) == len(np.unique(stored))  # no key twice
    assert set(stored.tolist()) == set(np.unique(keys[valid]).tolist())


def test_hash_matches_numpy_unique_with_collisions():
    rng = np.random.default_rng(0)
    # few distinct keys, many repeats, plus keys that share a home slot modulo small tables
    keys = np.concatenate(
        [rng.integers(0, 3000, 40_000), rng.integers(-(1 << 40), 1 << 40, 500), np.full(50, EMPTY)]
    ).astype(np.int64)
    rng.shuffle(keys)
    table = KeyTable(64)  # far too small: must grow
    slots = table.insert(torch.from_numpy(keys)).numpy()
    _check_table(table, keys, slots)
    # same key -> same slot, distinct keys -> distinct slots: the slot is np.unique's inverse up to renaming
    _, inv = np.unique(keys[keys != EMPTY], return_inverse=True)
    pairs = np.unique(np.stack([inv, slots[keys != EMPTY]]), axis=1)
    assert pairs.shape[1] == inv.max() + 1


def test_keys_differing_only_in_high_bits_do_not_cluster():
    """A wall of voxels that differ in x (the high bits of a voxel key) at 50% load: with a hash
    that ignored high key bits they shared homes and insertion ran out of probes."""
    vx, vy = np.meshgrid(np.arange(400), np.arange(80), indexing="ij")
    keys = torch.from_numpy(
        ((vx.astype(np.int64) + (1 << 20)) << 42) | ((vy.astype(np.int64) + (1 << 20)) << 21) | (1 << 20)
    ).reshape(-1)
    table = KeyTable(len(keys))
    slots = table.insert(keys)
    assert table.capacity <= 4 * len(keys) and (slots >= 0).all()
    assert torch.equal(table.table[slots], keys) and len(torch.unique(slots)) == len(keys)


def test_hash_fills_to_capacity_then_grows():
    rng = np.random.default_rng(1)
    table = KeyTable(256)
    keys = rng.choice(1 << 30, size=256, replace=False).astype(np.int64)
    slots = table.insert(torch.from_numpy(np.repeat(keys, 3)), max_load=3.0).numpy()
    assert table.capacity == 256 and table.occupied() == 256  # every slot used, no growth
    _check_table(table, np.repeat(keys, 3), slots)
    old_slots = slots[::3]
    more = np.concatenate([keys, [(1 << 31) + 7]]).astype(np.int64)
    slots = table.insert(torch.from_numpy(more), max_load=3.0).numpy()  # one key too many: overflow -> grow
    assert table.capacity == 512
    _check_table(table, more, slots)
    moved = table.remap(torch.arange(256), fill=-1).numpy()  # slot-aligned data follows the rehash
    np.testing.assert_array_equal(moved[slots[:256]], old_slots)
    assert (moved >= 0).sum() == 256


@pytest.mark.parametrize("by_view", [False, True])
def test_majority_vote_matches_numpy(by_view):
    rng = np.random.default_rng(2)
    m = 20_000
    slots = rng.integers(-1, 300, m)
    labels = rng.integers(-1, 6, m)
    views = rng.integers(0, 4, m)
    weights = np.array([1, 1, 1, 3], np.int32)
    label, share = majority_vote(
        torch.from_numpy(slots),
        torch.from_numpy(labels),
        300,
        torch.from_numpy(views) if by_view else None,
        torch.from_numpy(weights) if by_view else None,
    )
    ok = (slots >= 0) & (labels >= 0)
    pixels = np.zeros((300, 6), np.int64)
    np.add.at(pixels, (slots[ok], labels[ok]), 1)
    if by_view:  # one vote per (voxel, view, label), weighted by view
        seen = np.zeros((300, 4, 6), bool)
        seen[slots[ok], views[ok], labels[ok]] = True
        votes = (seen * weights[None, :, None]).sum(1)
    else:
        votes = pixels
    label, share = label.numpy(), share.numpy()
    has = votes.sum(1) > 0
    assert (label[~has] == -1).all()
    rows = np.nonzero(has)[0]
    np.testing.assert_array_equal(votes[rows, label[rows]], votes[rows].max(1))  # most votes
    tied = votes[rows] == votes[rows].max(1, keepdims=True)
    np.testing.assert_array_equal(pixels[rows, label[rows]], np.where(tied, pixels[rows], -1).max(1))  # then pixels
    np.testing.assert_allclose(share[rows], votes[rows].max(1) / votes[rows].sum(1), rtol=1e-6)


def test_voxel_keys_match_numpy_backprojection():
    rng = np.random.default_rng(3)
    intr = Intrinsics(50.0, 52.0, 15.5, 11.5, 32, 24)
    depth = rng.uniform(0.5, 3.0, (2, 24, 32)).astype(np.float32)
    depth[0, :3] = 0
    c2w = np.stack([np.eye(4), np.eye(4)]).astype(np.float32)
    c2w[1, :3, 3] = (0.3, -0.2, 0.1)
    keys = voxel_keys(torch.from_numpy(depth), torch.from_numpy(c2w), intr.K, 0.07).numpy()
    r, c = np.mgrid[:24, :32]
    for t in range(2):
        d = depth[t]
        cam = np.stack([(c - intr.cx) / intr.fx * d, (r - intr.cy) / intr.fy * d, d], -1).reshape(-1, 3)
        world = cam @ c2w[t, :3, :3].T.astype(np.float64) + c2w[t, :3, 3]
        v = np.floor(world / 0.07).astype(np.int64) + (1 << 20)
        ref = (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]
        ref[d.reshape(-1) == 0] = EMPTY
        got = keys[t * 768 : (t + 1) * 768]
        # float32 vs float64 may put a point right on a voxel face into the neighbour
        assert (got == ref).mean() > 0.99


CATS = {
    1: Category(1, "wall", False),
    2: Category(2, "rug", False),
    5: Category(5, "table", True),
    6: Category(6, "chair", True),
    7: Category(7, "sofa", True),
}


def _plane_view(shift_px: int, ids: np.ndarray, segs: dict[int, int], index: int) -> tuple[Frame, np.ndarray]:
    """A camera looking at the plane z = 2, moved sideways by `shift_px` pixels' worth."""
    intr = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
    depth = np.full((30, 40), 2.0, np.float32)
    pose = np.eye(4)
    pose[0, 3] = shift_px * 2.0 / 40.0
    labels = PanopticLabels(ids.astype(np.int32), {i: Segment(i, c) for i, c in segs.items()}, CATS)
    frame = Frame(
        index,
        index,
        float(index),
        f"f{index}",
        np.zeros((30, 40, 3), np.uint8),
        depth,
        intr,
        pose_gt=pose,
        pseudo_labels=labels,
    )
    return frame, pose


def _world_columns(shift_px: int) -> np.ndarray:
    return np.arange(40) + shift_px  # world column of each image column (plane parallel to image)


@pytest.mark.parametrize("persistent", [False, True])
def test_stl_makes_inconsistent_views_agree(persistent):
    # world: columns < 30 are a chair, >= 30 a table. Each view numbers them differently, one view
    # calls the chair a sofa, one view misses part of the table (void) and one bleeds the chair
    # into the table.
    views = []
    for t, (shift, chair_id, table_id, chair_cls) in enumerate([(0, 3, 9, 6), (4, 12, 2, 7), (8, 5, 6, 6)]):
        wc = _world_columns(shift)
        ids = np.where(wc < 30, chair_id, table_id)[None].repeat(30, 0)
        if t == 1:
            ids[:, (wc >= 30) & (wc < 34)] = 0  # void
        if t == 2:
            ids[:10, (wc >= 30) & (wc < 32)] = chair_id  # bleeding
        views.append(_plane_view(shift, ids, {chair_id: chair_cls, table_id: 5}, t))
    stl = SpatialTemporalLifting(STLConfig(voxel_size=0.05, persistent=persistent, min_pixels=5), CATS)
    res = stl(views)
    for lab, (frame, _) in zip(res.labels, views):
        wc = _world_columns(int(round(frame.pose_gt[0, 3] * 20)))
        sem = lab.semantic()
        chair_px = lab.ids[:, wc < 29]
        table_px = lab.ids[:, wc >= 31]
        assert len(np.unique(chair_px)) == 1 and len(np.unique(table_px)) == 1
        assert (sem[:, wc < 29] == 6).all()  # the flicker to sofa is voted away
        assert (sem[:, wc >= 31] == 5).all()  # voids filled, bleeding removed
    ids0 = res.labels[0].ids[15, 10]
    assert all(lab.ids[15, 10 - 4 * t] == ids0 for t, lab in enumerate(res.labels))  # same id across views
    if persistent:  # the memory gives back each view's refined labels without a vote
        for lab, (frame, pose) in zip(res.labels, views):
            assert np.array_equal(stl.recall(frame, pose).ids, lab.ids)
    assert res.points == 3 * 30 * 40


def test_stl_persistent_keeps_ids_over_windows():
    views = [
        _plane_view(s, np.where(_world_columns(s) < 30, 4 + t, 20 + t)[None].repeat(30, 0), {4 + t: 6, 20 + t: 5}, t)
        for t, s in enumerate([0, 3, 6, 9])
    ]
    stl = SpatialTemporalLifting(STLConfig(persistent=True, min_pixels=5), CATS)
    first = stl(views[:2]).labels
    second = stl(views[2:]).labels
    chair_first = first[0].ids[5, 0]
    chair_second = second[1].ids[5, 0]  # world column 9: the chair in both windows
    assert chair_first == chair_second
    fresh = SpatialTemporalLifting(STLConfig(persistent=False, min_pixels=5), CATS)
    fresh(views[:2])
    assert len(fresh.track_thing) == 2  # a fresh memory per call: 2 tracks for 2 objects


def test_votes_follow_a_voxel_table_rehash():
    rng = np.random.default_rng(4)
    table = KeyTable(1024)
    keys = torch.from_numpy(rng.choice(1 << 40, 300, replace=False).astype(np.int64))
    point_keys = keys[torch.from_numpy(rng.integers(0, 300, 5000))]
    slots = table.insert(point_keys, max_load=20.0)
    votes = VoteTable()
    votes.add(slots, torch.from_numpy(rng.integers(0, 5, 5000)), torch.from_numpy(rng.integers(0, 3, 5000)))
    before, share_before = votes.winners(table.capacity)[:2]
    old = KeyTable(1024)
    old.table = table.table.clone()  # the table as it was, to look the keys up in
    table.insert(
        torch.from_numpy(rng.choice(1 << 40, 3000, replace=False).astype(np.int64) + (1 << 41)), max_load=20.0
    )  # overflows: rehash into a larger table
    assert table.capacity > 1024 and table.before_growth is not None
    votes.remap_voxels(table.slot_map())
    after, share_after = votes.winners(table.capacity)[:2]
    new_slots, old_slots = table.lookup(keys), old.lookup(keys)
    torch.testing.assert_close(after[new_slots], before[old_slots])
    torch.testing.assert_close(share_after[new_slots], share_before[old_slots])
    assert (before[old_slots] >= 0).all()


@pytest.mark.parametrize("rule", ["by_class", "class_match", "voxels"])
def test_stuff_segment_keeps_its_class_track_where_another_stuff_class_was_seen_first(rule):
    # the first view calls the whole plane wall; the next three see a rug on its left half. By
    # voxels alone the rug segment lies on the wall's track; by class it has a track of its own.
    views = [_plane_view(0, np.full((30, 40), 3), {3: 1}, 0)]
    for t in (1, 2, 3):
        ids = np.where(np.arange(40) < 20, 8, 9)[None].repeat(30, 0)
        views.append(_plane_view(0, ids, {8: 2, 9: 1}, t))
    cfg = STLConfig(
        persistent=True,
        min_pixels=5,
        stuff_by_class=rule == "by_class",
        claim_same_kind=rule == "class_match",
        stuff_class_match=rule == "class_match",
    )
    stl = SpatialTemporalLifting(cfg, CATS)
    res = stl(views[:1])
    res = stl(views[1:])
    sem = res.labels[-1].semantic()
    if rule == "voxels":
        assert (sem[:, 2:18] == 1).all()  # the rug was absorbed by the wall's track
    else:
        assert (sem[:, 2:18] == 2).all() and (sem[:, 22:] == 1).all()  # 3 rug views outvote 1 wall view
    assert all(len(lab.segments) == len({s.category_id for s in lab.segments.values()}) for lab in res.labels)
    again = SpatialTemporalLifting(cfg, CATS)
    again.load_state_dict(stl.state_dict())  # a resumed run keeps each stuff class's track
    assert again.stuff_ids == stl.stuff_ids and len(again.stuff_ids) == (1 if rule == "voxels" else 2)
    later = (views[-1][0].with_(index=9), views[-1][1])  # one more rug view, not seen before
    for lifting in (stl, again):
        lifting([later])
    assert len(again.track_thing) == len(stl.track_thing)  # no new track for a known class


def test_stuff_tracks_of_one_class_are_one_segment_with_one_id_in_every_frame():
    # two views each see a floor patch the other does not, so STL opens two floor tracks; a third
    # view sees both patches: one floor segment, with the id the first views' floor had
    views = [
        _plane_view(0, np.where(np.arange(40) < 10, 3, 0)[None].repeat(30, 0), {3: 1}, 0),
        _plane_view(0, np.where(np.arange(40) >= 30, 4, 0)[None].repeat(30, 0), {4: 1}, 1),
    ]
    stl = SpatialTemporalLifting(STLConfig(persistent=True, min_pixels=5, fill_void=False), CATS)
    first = stl(views[:1]).labels[0]
    stl(views[1:2])
    cols = np.arange(40)
    both = _plane_view(0, np.where(cols < 10, 7, np.where(cols >= 30, 8, 0))[None].repeat(30, 0), {7: 1, 8: 1}, 2)
    last = stl([both]).labels[0]
    assert len(stl.track_thing) == 2 and not any(stl.track_thing)
    assert list(last.segments) == list(first.segments) and last.segments[int(first.ids[0, 0])].category_id == 1
    assert set(np.unique(last.ids[:, :10])) == set(np.unique(last.ids[:, 30:])) == {int(first.ids[0, 0])}


@pytest.mark.parametrize("same_kind", [True, False])
def test_a_thing_on_stuff_seen_first_keeps_one_track(same_kind):
    # a lamp on world columns 36-42 of a wall. Two views (world columns 0-39) miss it and call its
    # left part wall; three views (columns 4-43) see it, numbered differently each time. The first
    # of them gives its new right part a track; in the next ones most of the lamp's known voxels
    # still carry the wall's track, its own track the rest.
    views = [_plane_view(0, np.full((30, 40), 3), {3: 1}, t) for t in (0, 1)]
    for t in (2, 3, 4):
        wc = _world_columns(4)
        lamp = (wc >= 36) & (wc <= 42)
        views.append(_plane_view(4, np.where(lamp, 10 + t, 30 + t)[None].repeat(30, 0), {10 + t: 6, 30 + t: 1}, t))
    stl = SpatialTemporalLifting(STLConfig(persistent=True, min_pixels=5, claim_same_kind=same_kind), CATS)
    stl(views[:2])
    lamp_ids = [int(stl([v]).labels[0].ids[15, 36]) for v in views[2:]]  # image column 36: world 40
    assert (len(set(lamp_ids)) == 1) == same_kind


@pytest.mark.parametrize("split", [True, False])
def test_two_things_the_first_view_merged_are_split_by_the_views_that_do_not(split):
    # world: a chair on columns < 20, another on columns >= 20. The first view labels both one
    # segment; the next three label them apart. With the split, the later views' votes and the
    # first view's votes in the second chair's voxels go to a track of its own.
    views = [_plane_view(0, np.full((30, 40), 3), {3: 6}, 0)]
    for t in (1, 2, 3):
        ids = np.where(np.arange(40) < 20, 10 + t, 20 + t)[None].repeat(30, 0)
        views.append(_plane_view(0, ids, {10 + t: 6, 20 + t: 6}, t))
    stl = SpatialTemporalLifting(STLConfig(persistent=True, min_pixels=5, split_merged=split), CATS)
    for view in views:
        res = stl([view])
    ids = res.labels[0].ids
    left, right = np.unique(ids[:, 2:18]), np.unique(ids[:, 22:38])
    assert len(left) == 1 and len(right) == 1
    assert (left[0] != right[0]) == split  # without the split the first view's merge lasts
    if split:  # the earlier views' votes in the second chair's voxels moved with it
        assert (res.confidence[0][:, 22:38] == 1.0).all()
    state = stl.state_dict()
    again = SpatialTemporalLifting(STLConfig(persistent=True, min_pixels=5, split_merged=split), CATS)
    again.load_state_dict(state)
    assert again.split_evidence == stl.split_evidence


@pytest.mark.parametrize("keep", [True, False])
def test_a_segment_keeps_its_shape_unless_most_of_it_is_outvoted(keep):
    # world: a chair on columns < 20, a table beyond. Three views agree; a fourth bleeds the chair
    # three columns into the table and hallucinates a sofa on columns 30-34 of the table. The
    # bleed is a small part of its segment and stays with `keep_segments`; the sofa, outvoted in
    # all its voxels, becomes table either way.
    views = []
    for t in range(4):
        ids = np.where(np.arange(40) < 20, 10 + t, 20 + t)[None].repeat(30, 0)
        segs = {10 + t: 6, 20 + t: 5}
        if t == 3:
            ids[:, 20:23] = 10 + t
            ids[:, 30:35] = 40
            segs[40] = 7
        views.append(_plane_view(0, ids, segs, t))
    stl = SpatialTemporalLifting(STLConfig(persistent=True, min_pixels=5, keep_segments=keep), CATS)
    stl(views[:3])
    sem = stl(views[3:]).labels[0].semantic()
    assert (sem[:, 30:35] == 5).all()
    assert (sem[:, 20:23] == (6 if keep else 5)).all()
    assert (sem[:, :20] == 6).all() and (sem[:, 23:30] == 5).all()


@pytest.mark.parametrize("min_found", [0.0, 0.5])
def test_a_track_found_in_few_of_the_frames_that_see_it_is_culled(min_found):
    # world: a floor. One view hallucinates a rug on world columns 40-49, which no view had seen;
    # the next views, at the same place, label those columns void, and fill them from the voxels.
    views = [_plane_view(0, np.full((30, 40), 3), {3: 1}, 0)]
    wc = _world_columns(10)
    views.append(_plane_view(10, np.where(wc >= 40, 4, 3)[None].repeat(30, 0), {3: 1, 4: 2}, 1))
    views += [_plane_view(10, np.where(wc >= 40, 0, 3 + t)[None].repeat(30, 0), {3 + t: 1}, t) for t in range(2, 9)]
    cfg = STLConfig(persistent=True, min_pixels=5, min_found=min_found, found_after=5)
    stl = SpatialTemporalLifting(cfg, CATS)
    classes = [stl([v]).labels[0].semantic()[15] for v in views]
    assert (classes[1][wc >= 40] == 2).all() and (classes[4][wc >= 40] == 2).all()  # rug, found 1 in 4
    rug_later = classes[8][wc >= 40]
    assert (rug_later == (2 if min_found == 0 else -1)).all()  # seen in 8 frames, found in 1: culled
    assert all((c[wc < 40] == 1).all() for c in classes[1:])  # the floor, found in every frame, stays
    recalled = stl.recall(*views[8]).semantic()[15]
    assert (recalled[wc >= 40] == (2 if min_found == 0 else -1)).all()
