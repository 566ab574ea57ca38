"""Off-path augmentation (beyond the paper, issue 22): offset views from the render stage,
their relabelling in the trainer, and traversability negatives (r_s' > r_s, t_gt = 0)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_render import SRC, make_stores, stages

from exaug.pipeline.errors import InputError
from exaug.pipeline.manifests import validate_camera
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import CloudStore, ShardStore
from exaug.pipeline.viewsynth import approach_offsets, offpath_offsets
from exaug.trainer.dataset import ShardDataset, collate, relabel_offpath
from exaug.trainer.geometry import relative_pose
from exaug.trainer.objective import traversability_gt
from exaug.trainer.synthetic import write_synthetic_shard

OFF = {"lateral": 0.3, "yaw": 0.4, "seed": 0}


def test_offsets_are_a_function_of_seed_and_frame_alone():
    a = offpath_offsets(range(10), 0.3, 0.4, seed=1)
    assert np.array_equal(offpath_offsets([3, 4, 5], 0.3, 0.4, seed=1), a[3:6])  # any partitioning
    assert np.array_equal(offpath_offsets(range(10), 0.3, 0.4, seed=1), a)
    assert not np.array_equal(offpath_offsets(range(10), 0.3, 0.4, seed=2), a)
    assert (a[:, 0] == 0).all() and (np.abs(a[:, 1]) <= 0.3).all() and (np.abs(a[:, 2]) <= 0.4).all()
    assert np.std(a[:, 1]) > 0.1 and np.std(a[:, 2]) > 0.1


def test_approach_views_stop_short_of_the_nearest_cloud_point_and_face_it():
    """A near-contact offset puts the robot g ~ U(gap) m short of its frame's nearest cloud point
    (planar), facing it within +-yaw/2; a frame without a point beyond g keeps its lateral offset."""
    lateral = offpath_offsets(range(3), 0.3, 0.4, seed=0)
    pts = np.array([[2.0, 0.0, 0.3], [3.0, 1.0, 0.3], [0.0, 1.0, 0.3],  # frame 0: 2 m ahead (1 m beside)
                    [1.5, -1.5, 0.2], [4.0, 0.0, 0.2],   # frame 1: 45 degrees to the right, 2.1 m
                    [0.05, 0.0, 0.2], [-1.0, 0.0, 0.2]], np.float32)  # frame 2: nothing ahead beyond the gap
    offs = np.array([0, 3, 5, 7])
    a = approach_offsets(range(3), lateral, pts, offs, share=1.0, gap=(0.2, 0.4), yaw=0.4, seed=0, cone=0.8,
                         reach=2.0)
    for k, (target, bearing) in enumerate([((2.0, 0.0), 0.0), ((1.5, -1.5), -math.pi / 4)]):
        d = math.hypot(target[0] - a[k, 0], target[1] - a[k, 1])
        assert 0.2 <= d <= 0.4 + 1e-9
        assert math.atan2(target[1] - a[k, 1], target[0] - a[k, 0]) == pytest.approx(bearing, abs=1e-9)
        assert abs(a[k, 2] - bearing) <= 0.2 + 1e-9
    assert np.array_equal(a[2], lateral[2])
    # share 0: the lateral offsets; any partitioning gives the same offsets
    assert np.array_equal(approach_offsets(range(3), lateral, pts, offs, share=0.0), lateral)
    one = approach_offsets([1], lateral[1:2], pts[3:5], offs[1:3] - 3, share=1.0, gap=(0.2, 0.4), yaw=0.4, seed=0,
                           cone=0.8, reach=2.0)
    # beyond reach + gap: the lateral offset (the trainer's clouds would not cover the move)
    near = approach_offsets(range(3), lateral, pts, offs, share=1.0, gap=(0.2, 0.4), yaw=0.4, seed=0, reach=1.0)
    assert np.array_equal(near, lateral)
    assert np.array_equal(one[0], a[1])


def test_render_stage_writes_approach_views_from_the_clouds(tmp_path):
    ep, dp, rgb = make_stores(tmp_path)
    cs, rs = stages(tmp_path, ep, dp, SRC)
    rs.config["offpath"] = dict(OFF, approach=1.0, approach_gap=[0.1, 0.3], approach_cone=1.2, approach_reach=3.0)
    run_stage(cs, progress=False)
    run_stage(rs, progress=False)
    sh = ShardStore(rs.out)
    assert sh.attrs["offpath"]["approach"] == 1.0
    clouds = CloudStore(cs.out)
    want = approach_offsets(range(len(rgb)), offpath_offsets(range(len(rgb)), 0.3, 0.4, 0),
                            np.asarray(clouds.root["clouds/points"][:]), clouds.offsets, 1.0, (0.1, 0.3), 0.4, 0,
                            1.2, 3.0)
    offs = np.asarray(sh.data["offpath"][:])
    assert np.array_equal(offs, want) and (offs[:, 0] != 0).any()
    moved = [i for i in range(len(rgb)) if offs[i, 0] != 0]
    assert not np.array_equal(np.asarray(sh.data["offpath_image"][moved[0]]), np.asarray(sh.data["image"][moved[0]]))


def test_relabelling_with_a_known_offset_and_goal_is_exact():
    off = np.array([0.0, 0.3, 0.4])
    goal = np.array([1.0, 0.0, 0.0])  # 1 m straight ahead of the recorded robot
    pts = np.array([[1.0, 0.0, 0.5], [0.0, 0.3, 0.3]], np.float32)  # the goal's spot; the offset origin
    g, p = relabel_offpath(off, goal, pts)
    c, s = math.cos(0.4), math.sin(0.4)
    # (1, -0.3) from the offset origin, rotated by -0.4; yaw -0.4
    assert g == pytest.approx([c * 1.0 + s * -0.3, -s * 1.0 + c * -0.3, -0.4], abs=1e-12)
    assert p[0] == pytest.approx([g[0], g[1], 0.5], abs=1e-6)
    assert p[1] == pytest.approx([0.0, 0.0, 0.3], abs=1e-6)
    # the relabelled goal is the goal's pose relative to the offset robot's pose, both in odometry
    a = np.array([2.0, -1.0, 0.7])
    off_world = np.array([a[0] - 0.3 * math.sin(0.7), a[1] + 0.3 * math.cos(0.7), 0.7 + 0.4])
    goal_world = np.array([a[0] + math.cos(0.7), a[1] + math.sin(0.7), 0.7])
    assert relative_pose(off_world, goal_world) == pytest.approx(g, abs=1e-12)


def test_render_stage_writes_offset_views_that_are_a_moved_camera(tmp_path):
    ep, dp, rgb = make_stores(tmp_path)
    cs, rs = stages(tmp_path, ep, dp, SRC)
    rs.config["offpath"] = {"lateral": 0.0, "yaw": 0.0, "seed": 0}
    run_stage(cs, progress=False)
    run_stage(rs, progress=False)
    sh = ShardStore(rs.out)
    # a zero offset is the recorded view, to the byte
    assert np.array_equal(np.asarray(sh.data["offpath_image"][:]), np.asarray(sh.data["image"][:]))
    assert sh.attrs["offpath"] == {"lateral": 0.0, "yaw": 0.0, "seed": 0}
    # a real offset: each frame's view is the one of the camera moved by that frame's offset
    _, rs2 = stages(tmp_path, ep, dp, SRC, name="off.zarr")
    rs2.inputs["clouds"] = rs.inputs["clouds"]
    rs2.config["offpath"] = dict(OFF)
    run_stage(rs2, progress=False)
    sh2 = ShardStore(rs2.out)
    offs = np.asarray(sh2.data["offpath"][:])
    assert np.array_equal(offs, offpath_offsets(range(len(rgb)), 0.3, 0.4, 0))
    for i in (0, 4):
        _, dy, dyaw = offs[i]
        x, y = SRC["mount"]["xyz"][:2]
        moved = dict(SRC, name=f"moved{i}", mount={"xyz": [x * math.cos(dyaw) - y * math.sin(dyaw),
                                                          x * math.sin(dyaw) + y * math.cos(dyaw) + dy, 0.5],
                                                   "rpy": [0.0, 0.0, dyaw]})
        _, rs3 = stages(tmp_path, ep, dp, validate_camera(moved), name=f"moved{i}.zarr")
        rs3.inputs["clouds"] = rs.inputs["clouds"]
        run_stage(rs3, progress=False)
        want = np.asarray(ShardStore(rs3.out).data["image"][i]).astype(int)
        got = np.asarray(sh2.data["offpath_image"][i]).astype(int)
        assert np.mean(np.abs(want - got) <= 1) > 0.99, i
        assert not np.array_equal(got, np.asarray(sh2.data["image"][i]))


@pytest.fixture(scope="module")
def off_shard(tmp_path_factory):
    return write_synthetic_shard(tmp_path_factory.mktemp("off") / "gs.zarr", episodes=3, frames=40, size=(32, 32),
                                 offpath=OFF, with_truth=False)


def test_offpath_samples_use_the_offset_view_relabelled(off_shard):
    ds = ShardDataset([off_shard], n_steps=4, length=200, seed=3, split="all", radius_range=(0.0, 0.6),
                      offpath=0.5)
    base = ShardDataset([off_shard], n_steps=4, length=200, seed=3, split="all", radius_range=(0.0, 0.6))
    sh = ShardStore(off_shard)
    offs = np.asarray(sh.data["offpath"][:])
    used = 0
    for i in range(60):
        a, b = ds[i], base[i]
        assert torch.equal(a["image_g"], b["image_g"]) and a["frame_c"] == b["frame_c"]  # the paper's draw kept
        c = int(a["frame_c"])
        if a["offpath"].abs().sum() == 0:
            assert torch.equal(a["image_c"], b["image_c"]) and torch.equal(a["goal_pose"], b["goal_pose"])
            continue
        used += 1
        assert torch.equal(a["offpath"], torch.tensor(offs[c], dtype=torch.float32))
        assert torch.equal(a["image_c"], 255 - b["image_c"])  # the off-path view
        g, _ = relabel_offpath(offs[c], b["goal_pose"].double().numpy(), np.zeros((0, 3)))
        assert a["goal_pose"].numpy() == pytest.approx(g, abs=1e-5)
        # every cloud point moved by the same rigid motion (heights unchanged)
        if len(b["cloud_points"]):
            _, q = relabel_offpath(offs[c], np.zeros(3), b["cloud_points"].numpy())
            assert a["cloud_points"].numpy() == pytest.approx(q, abs=1e-5)
    assert 15 <= used <= 45
    # deterministic: the same sample in a fresh dataset
    again = ShardDataset([off_shard], n_steps=4, length=200, seed=3, split="all", radius_range=(0.0, 0.6),
                         offpath=0.5)
    assert all(torch.equal(ds[i]["image_c"], again[i]["image_c"]) for i in range(10))


def test_offpath_needs_offset_views_and_clouds_that_cover_them(tmp_path, off_shard):
    plain = write_synthetic_shard(tmp_path / "plain.zarr", episodes=2, frames=20, size=(16, 16), with_truth=False)
    with pytest.raises(InputError, match="off-path views"):
        ShardDataset([plain], offpath=0.5, split="all")
    # r_s + |dy| beyond what the clouds cover: the recorded view is used instead, never a truncated cloud
    ds = ShardDataset([off_shard], n_steps=4, length=50, seed=0, split="all", radius=1.0, offpath=1.0)
    ix = ds.index[0]
    for i in range(50):
        s, c, _, r, _ = ds.draw(i)
        off, _ = ds.draw_extra(i, s, c, r)
        assert off == (abs(ix.offpath[c, 1]) + r <= ix.cover + 1e-9)


def _tgt_zero_fraction(ds, n=256):
    """The t_gt = 0 fraction of an oracle's waypoints (straight to the goal) over n samples."""
    b = collate([ds[i] for i in range(n)])
    t = torch.linspace(0.25, 1.0, 4)
    wp = b["goal_pose"][:, None, :] * t[None, :, None]
    r_t = b.get("radius_trav", b["radius"])
    return 1.0 - traversability_gt(wp, b["cloud_points"], b["cloud_valid"], r_t, b["band"]).mean().item()


def test_traversability_negatives_rise_with_offsets_and_a_larger_r_s_prime(off_shard):
    kw = dict(n_steps=4, length=256, seed=0, split="all", radius_range=(0.0, 0.5))
    paper = _tgt_zero_fraction(ShardDataset([off_shard], **kw))
    off = _tgt_zero_fraction(ShardDataset([off_shard], offpath=1.0, **kw))
    extra = _tgt_zero_fraction(ShardDataset([off_shard], offpath=1.0, radius_trav_extra=(0.0, 0.5), **kw))
    assert paper < off < extra and extra > 2 * paper + 0.02, (paper, off, extra)
    ds = ShardDataset([off_shard], radius_trav_extra=(0.1, 0.3), **kw)
    for i in range(20):
        smp = ds[i]
        assert float(smp["radius"]) + 0.1 - 1e-6 <= float(smp["radius_trav"]) <= float(smp["radius"]) + 0.3 + 1e-6


@pytest.mark.parametrize("edit,named", [({"approach": 1.5}, "approach a share"),
                                        ({"approach_gap": [0.5, 0.1]}, "approach_gap [lo, hi]"),
                                        ({"approach_cone": 2.0}, "approach_cone"),
                                        ({"approach_reach": 0}, "approach_reach"),
                                        ({"radius_trav_extra": [1.0, 0.0]}, "radius_trav_extra [lo, hi]")])
def test_a_bad_offpath_setting_is_named(edit, named):
    from exaug.experiments.schemas import _offpath_check

    assert named in _offpath_check(edit)
    assert _offpath_check({"approach": 0.5, "approach_gap": [0.1, 0.3], "approach_cone": 0.8,
                           "approach_reach": 1.0, "radius_trav_extra": [0.0, 0.5]}) is None
