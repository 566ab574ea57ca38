"""The trainer end to end on tiny synthetic shard stores: pairs, mixing, policy limits,
training with resume, evaluation tables and the conditioning check."""

import json
import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from exaug.cli import main as cli
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.manifests import ManifestError
from exaug.trainer.dataset import ShardDataset, ShardSource, collate
from exaug.trainer.evaluate import evaluate
from exaug.trainer.geometry import relative_pose
from exaug.trainer.loading import load_policy
from exaug.trainer.objective import cylinder_mask
from exaug.trainer.policy import Policy
from exaug.trainer.scene import TruthScenes
from exaug.trainer.synthetic import write_synthetic_shard
from exaug.trainer.train import train

torch.set_num_threads(1)
#: The synthetic shards' body height band [m] (write_synthetic_shard's default).
BAND = (0.2, 0.65)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    gs = write_synthetic_shard(d / "gs.zarr", dataset="gs", episodes=3, frames=20, size=(32, 32), rate=3.0,
                               pair_window=12, seed=1)
    kitti = write_synthetic_shard(d / "kitti.zarr", dataset="kitti", episodes=2, frames=20, size=(48, 40),
                                  rate=10.0, pair_window=2, speed=1.0, seed=2, with_truth=False)
    return gs, kitti


def _poses(path):
    from exaug.pipeline.stores import ShardStore

    s = ShardStore(path)
    return np.asarray(s.data["pose"][:]), s.episode_of(np.arange(s.n_frames))


def test_sample_keys_goal_pose_and_pair_window(shards):
    gs, kitti = shards
    ds = ShardDataset([gs, kitti], n_steps=8, seed=3, image_size=(32, 32))
    poses = [_poses(gs), _poses(kitti)]
    for i in range(60):
        x = ds[i]
        s, c, g = int(x["source"]), int(x["frame_c"]), int(x["frame_g"])
        pose, ep = poses[s]
        assert ep[c] == ep[g], "a pair never crosses an episode boundary"
        assert 1 <= g - c <= (12 if s == 0 else 2), "goal at most N_p frames ahead (12 GS, 2 KITTI)"
        assert x["goal_pose"].numpy() == pytest.approx(relative_pose(pose[c], pose[g]), abs=1e-5)
        assert 0.0 <= x["radius"] <= 1.0 and 0.5 <= x["w_limit"] <= 1.5
        assert x["image_c"].shape == (3, 32, 32) and x["image_c"].dtype == torch.uint8
        assert x["cloud_points"].shape[1] == 3 and len(x["cloud_points"]) == len(x["cloud_weights"])
        assert x["vel_target"].shape == (8, 2)
    # dt spans the whole window: N_p / (rate * N_s)
    assert ds.index[0].dt == pytest.approx(12 / (3.0 * 8)) and ds.index[1].dt == pytest.approx(2 / (10.0 * 8))


def test_samples_are_reproducible_and_seeded(shards):
    a = ShardDataset([shards[0]], seed=5)[7]
    b = ShardDataset([shards[0]], seed=5)[7]
    c = ShardDataset([shards[0]], seed=6)[7]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in ("radius", "frame_c", "w_limit"))


def test_weights_set_the_mixture(shards):
    ds = ShardDataset([ShardSource(shards[0], weight=3.0), ShardSource(shards[1], weight=1.0)], seed=0)
    frac = np.mean([ds.draw(i)[0] == 0 for i in range(2000)])
    assert frac == pytest.approx(0.75, abs=0.04)


def test_held_out_episodes_are_disjoint_from_training(shards):
    train_ds = ShardDataset([shards[0]], split="train")
    test_ds = ShardDataset([shards[0]], split="test")
    _, ep = _poses(shards[0])
    tr = {int(ep[train_ds.draw(i)[1]]) for i in range(300)}
    te = {int(ep[test_ds.draw(i)[1]]) for i in range(300)}
    assert te == {2} and tr == {0, 1}  # 3 episodes, holdout 0.2 -> the last one


def test_collate_pads_clouds_with_a_mask(shards):
    ds = ShardDataset([shards[0]], seed=0)
    samples = [ds[i] for i in range(5)]
    b = collate(samples)
    n = [len(s["cloud_points"]) for s in samples]
    assert b["cloud_points"].shape == (5, max(n), 3)
    assert b["cloud_valid"].sum(dim=1).tolist() == n
    assert b["cloud_weights"][~b["cloud_valid"]].abs().sum() == 0


def test_policy_respects_the_limits_and_r_s_prime_only_moves_traversability():
    torch.manual_seed(0)
    p = Policy(n_steps=5, width=0.25, hidden=32).eval()
    B = 6
    img = torch.randint(0, 255, (B, 3, 24, 40), dtype=torch.uint8)
    r, wl = torch.rand(B), 0.5 + torch.rand(B)
    vmax, dt = torch.full((B,), 0.7), torch.full((B,), 0.4)
    with torch.no_grad():
        o = p(img, img.flip(0), r, wl, vmax, dt)
        o2 = p(img, img.flip(0), r, wl, vmax, dt, radius_trav=r + 0.5)
    v, w = o["vel"][..., 0], o["vel"][..., 1]
    assert (v >= 0).all() and (v <= 0.7).all() and (w.abs() <= wl[:, None]).all()
    assert o["waypoints"].shape == (B, 5, 3) and ((o["trav"] > 0) & (o["trav"] < 1)).all()
    assert torch.equal(o["vel"], o2["vel"]) and not torch.equal(o["trav"], o2["trav"])
    # The limits are scales, not clips: a saturated head turns at exactly +-w_l and drives at v_max,
    # so halving w_l halves the largest turn the policy can make.
    with torch.no_grad():
        p.fcv[-1].bias.fill_(20.0)
        o = p(img, img.flip(0), r, wl, vmax, dt)
    assert torch.allclose(o["vel"][..., 1], wl[:, None].expand(B, 5)) and torch.allclose(o["vel"][..., 0], vmax[0])


def _cfg(stores, out, **kw):
    cfg = {"out": str(out), "shards": [{"path": str(stores[0]), "weight": 2.0}, str(stores[1])], "steps": 6,
           "batch_size": 4, "image_size": [32, 32], "model": {"width": 0.25, "hidden": 32}, "workers": 0,
           "log_every": 2, "checkpoint_every": 3}
    cfg.update(kw)
    return cfg


def test_train_writes_a_run_and_resumes_to_the_same_weights(shards, tmp_path):
    full = train(_cfg(shards, tmp_path / "full"), progress=False)
    lines = [json.loads(x) for x in (full / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [2, 4, 6]
    assert {"pose", "geo", "diff", "trav", "total"} <= set(lines[0])
    for r in lines:  # the full variant minimises J = J_pose + w_g J_geo + w_d J_diff + w_t J_trav
        assert math.isfinite(r["loss"]) and r["loss"] == pytest.approx(r["total"])
        assert r["total"] == pytest.approx(r["pose"] + 5e3 * r["geo"] + 0.025 * r["diff"] + 0.25 * r["trav"],
                                           rel=1e-5)
    assert (full / "checkpoints" / "step_0000003.pt").is_file() and (full / "model.pt").is_file()
    # Interrupted after 3 steps, then resumed: the same weights as the uninterrupted run.
    half = train(_cfg(shards, tmp_path / "half", steps=3), progress=False)
    resumed = train(_cfg(shards, half, steps=6), progress=False)
    a, _ = load_policy(full)
    b, _ = load_policy(resumed)
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(x.float(), y.float(), atol=1e-5), k
    # A finished run of the same config is a cache hit (the summary is not rewritten).
    mtime = (full / "train.json").stat().st_mtime_ns
    train(_cfg(shards, tmp_path / "full"), progress=False)
    assert (full / "train.json").stat().st_mtime_ns == mtime


def test_a_policy_with_nan_weights_or_foreign_tensors_is_refused_naming_the_file(shards, tmp_path):
    run = train(_cfg(shards, tmp_path / "run", steps=2), progress=False)
    ck = torch.load(run / "model.pt", weights_only=False)
    name = next(k for k, v in ck["model"].items() if v.is_floating_point())
    ck["model"][name] = torch.full_like(ck["model"][name], float("nan"))
    torch.save(ck, run / "model.pt")
    with pytest.raises(StageError, match=f"model.pt: 1 weight tensor.*NaN or Inf.*{name}"):
        load_policy(run)  # a diverged run would drive, and stand still, without a word
    ck["model"] = {"cnn.0.weight": torch.zeros(3)}  # another network's tensors
    torch.save(ck, run / "model.pt")
    with pytest.raises(StageError, match="model.pt: not a policy checkpoint this exaug can load"):
        load_policy(run)


#: model.pt contents a careless or hostile user may leave in a run folder; (checkpoint edit, words
#: of the one error line).  ``base`` is a real checkpoint of this trainer.
HOSTILE_MODELS = {
    "a-list": (lambda base: [1, 2, 3], "got list"),
    "dvmpc-without-its-parts": (lambda base: {"kind": "dvmpc"}, "its 'model' is NoneType"),
    "dvmpc-config-a-list": (lambda base: {"kind": "dvmpc", "policy_config": [1], "model": {}}, "TypeError"),
    "dvmpc-config-missing-networks": (lambda base: {"kind": "dvmpc", "policy_config": {"n_steps": 8}, "model": {}},
                                      "KeyError: 'predictor'"),
    "policy-config-a-list": (lambda base: dict(base, policy_config=[1, 2]), "TypeError"),
    "policy-config-bad-value": (lambda base: dict(base, policy_config=dict(base["policy_config"], width="wide")),
                                "ValueError"),
    "wrong-shapes": (lambda base: dict(base, model={k: torch.zeros(2, 2) for k in base["model"]}),
                     "the file holds (2, 2), its policy_config builds"),
    "model-a-list": (lambda base: dict(base, model=[1]), "its 'model' is list"),
    "config-a-list": (lambda base: dict(base, config=[1]), "TypeError"),
    "input-size-not-a-size": (lambda base: dict(base, input_size="ab"), "input_size 'ab'"),
    "input-mask-a-list": (lambda base: dict(base, input_mask=[1, 2]), "input_mask is list"),
}


@pytest.mark.parametrize("case", HOSTILE_MODELS)
def test_a_damaged_or_foreign_model_pt_is_one_error_naming_the_file(shards, tmp_path, case):
    """Whatever a model.pt holds, loading it (navigate, evaluate, the closed loop) is a StageError
    naming the file and what was wrong (exit 1), never a KeyError / TypeError / AttributeError."""
    run = train(_cfg(shards, tmp_path / "run", steps=1), progress=False)
    edit, words = HOSTILE_MODELS[case]
    torch.save(edit(torch.load(run / "model.pt", weights_only=False)), run / "model.pt")
    with pytest.raises(StageError) as ei:
        load_policy(run)
    assert str(run / "model.pt") in str(ei.value) and words in str(ei.value), ei.value


def test_a_model_pt_whose_config_claims_a_huge_network_is_refused_before_allocating_it(shards, tmp_path):
    """policy_config hidden = 10^8 claims 2e16 parameters, which the loader would try to allocate
    before load_state_dict saw the mismatch: the network is built on the meta device first and
    refused by its shapes (peak RSS of the loading process measured: 0.28 GB alone, 1.7 GB once inside
    the whole suite on a shared machine; asserted < 3 GB, where the claimed network is 8e16 bytes)."""
    import subprocess
    import sys

    run = train(_cfg(shards, tmp_path / "run", steps=1), progress=False)
    ck = torch.load(run / "model.pt", weights_only=False)
    ck["policy_config"] = dict(ck["policy_config"], hidden=10**8)
    torch.save(ck, run / "model.pt")
    code = ("import resource, sys\nfrom exaug.trainer.loading import load_policy\nfrom exaug.pipeline.errors import StageError\n"
            f"try:\n    load_policy({str(run)!r})\nexcept StageError as e:\n    print(e)\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    msg, peak_kb = r.stdout.strip().splitlines()
    assert "model.pt: not a policy checkpoint" in msg and "its policy_config builds" in msg, r.stdout + r.stderr
    assert int(peak_kb) < 3 * 2**20, peak_kb


def test_train_refuses_bad_configs(shards, tmp_path):
    with pytest.raises(ManifestError, match="variant"):
        train(_cfg(shards, tmp_path / "x", variant="fancy"))
    with pytest.raises(ManifestError, match="stepz"):
        train(_cfg(shards, tmp_path / "x", stepz=3))
    with pytest.raises(StoreError, match="not a store"):
        train(_cfg(shards, tmp_path / "x", shards=[str(tmp_path / "missing.zarr")]))
    (tmp_path / "bad.yaml").write_text("shards: [a.zarr]\nvariant: nope\n")
    r = CliRunner().invoke(cli, ["train", str(tmp_path / "bad.yaml")])
    assert r.exit_code == 2 and "variant" in r.output


def test_collision_check_against_the_true_mesh(shards):
    # GS episode 0's first box stands 0.65 m left of its path at 35 % of the episode (a 0.4 m cube,
    # near face 0.45 m from the path).  Seen from that frame's pose, in its robot frame:
    from exaug.trainer.synthetic import DEFAULT_BOXES

    frac, side, half, _ = DEFAULT_BOXES[0]
    f = int(frac * 19)
    truth = TruthScenes([shards[0]], density=400.0)
    pts = torch.from_numpy(truth.points(0, f, reach=4.0))[None]
    valid = torch.ones(pts.shape[:2], dtype=torch.bool)
    wp = torch.tensor([[[0.0, side, 0.0], [0.0, -0.3, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    m, _ = cylinder_mask(wp, pts, valid, torch.tensor([0.35]), BAND)
    # inside the box: hit; 0.3 m to the right: clear; on the path with r = 0.35 < 0.45: clear
    assert m.any(dim=2)[0].tolist()[:3] == [True, False, False]
    # on the path with r = 0.5 > 0.45 (box edges are at 0.45 m and the box is axis-aligned, so
    # allow the rotation of the path): hit
    m, _ = cylinder_mask(wp, pts, valid, torch.tensor([0.6]), BAND)
    assert m.any(dim=2)[0, 2]


def test_evaluate_writes_both_tables_and_the_conditioning_check(shards, tmp_path):
    full = train(_cfg(shards, tmp_path / "full"), progress=False)
    imit = train(_cfg(shards, tmp_path / "imit", variant="imitation"), progress=False)
    res = evaluate({
        "out": str(tmp_path / "eval"), "shards": [str(shards[0])], "samples": 24, "batch_size": 12,
        "robot": {"name": "vizbot", "radius": 0.35, "w_max": 0.8},
        "methods": [{"label": "Random", "kind": "random"}, {"label": "Imitation Learning", "run": str(imit)},
                    {"label": "ExAug (full)", "run": str(full)}],
        "dataset_ablation": [{"datasets": ["gs", "kitti"], "run": str(full)}],
        "conditioning": {"run": str(full), "samples": 8, "plots": 1, "radii": [0.1, 1.0], "w_limits": [0.5, 1.5]},
    })
    assert [r["label"] for r in res["table_a"]] == ["Random", "Imitation Learning", "ExAug (full)"]
    # The ablation row of the same policy on the same evaluation set repeats its Table I[a] row.
    a_full, c_full = res["table_a"][2], res["table_c"][0]
    for k in ("pga", "pcf", "pta", "j", "j_dagger", "pcf_cloud", "goal_error_m"):
        assert c_full[k] == a_full[k], k
    # Per-dataset rows partition the samples; the overall PGA and PCF are their sample-weighted means.
    for r in res["table_a"]:
        parts = r["by_dataset"].values()
        assert sum(p["samples"] for p in parts) == r["samples"] == 24
        for k in ("pga", "pcf"):
            assert sum(p["samples"] * p[k] for p in parts) / 24 == pytest.approx(r[k]), (r["label"], k)
        assert r["j_dagger"] == pytest.approx(r["terms"]["pose"] + 5e3 * r["terms"]["geo"]
                                              + 0.025 * r["terms"]["diff"], rel=1e-5)
    # Methods without a traversability head have no PTA and no J (only J-dagger).
    assert [r["pta"] is None for r in res["table_a"]] == [True, True, False]
    assert res["table_a"][0]["j"] is None and res["table_a"][2]["j"] is not None
    assert res["pcf_source"] == "true world mesh"
    c = res["conditioning"]
    assert len(c["clearance_m"]) == 2 and len(c["turning_rad"]) == 2
    # w = w_l tanh(.) bounds the turning by construction: sum_i |w_i| dt <= w_l dt N_s.
    model, _ = load_policy(full)
    dt = ShardDataset([shards[0]], n_steps=model.n_steps).index[0].dt
    for wl, turn in zip(c["w_limits"], c["turning_rad"]):
        assert turn <= wl * dt * model.n_steps + 1e-6
    md = (tmp_path / "eval" / "tables.md").read_text()
    assert "Table I[a]" in md and "Table I[c]" in md and "| ✓ |   | ✓ |" in md
    for r in res["table_a"]:  # the markdown shows the numbers of tables.json, with their intervals
        iv = r["ci"]["pga"]
        assert iv["lo"] <= r["pga"] <= iv["hi"]
        assert f"| {r['label']} | " in md and f"{r['pga']:.3f} [{iv['lo']:.2f}, {iv['hi']:.2f}] |" in md
    assert json.loads((tmp_path / "eval" / "tables.json").read_text())["table_a"][2]["label"] == "ExAug (full)"
    assert (tmp_path / "eval" / "conditioning.png").stat().st_size > 1000


def test_a_method_of_several_seeds_is_their_mean_with_an_interval_and_paired_differences(shards, tmp_path):
    seeds = [train(_cfg(shards, tmp_path / f"full{k}", seed=k), progress=False) for k in range(2)]
    imit = train(_cfg(shards, tmp_path / "imit", variant="imitation"), progress=False)
    common = {"shards": [str(shards[0])], "samples": 24, "batch_size": 12,
              "robot": {"name": "vizbot", "radius": 0.35, "w_max": 0.8}}
    one = [evaluate(dict(common, out=str(tmp_path / f"e{k}"), methods=[{"label": "ExAug (full)", "run": str(r)}]))
           ["table_a"][0] for k, r in enumerate(seeds)]
    res = evaluate(dict(common, out=str(tmp_path / "eval"), methods=[
        {"label": "Random", "kind": "random"}, {"label": "Imitation Learning", "run": str(imit)},
        {"label": "ExAug (full)", "runs": [str(r) for r in seeds]}],
        conditioning={"runs": [str(r) for r in seeds], "samples": 8, "plots": 1, "radii": [0.1, 1.0],
                      "w_limits": [0.5, 1.5]}))
    full = res["table_a"][2]
    assert full["seeds"] == 2 and [p["pga"] for p in full["per_seed"]] == [o["pga"] for o in one]
    for k in ("pga", "pcf", "j_dagger"):  # every seed is scored on the same samples: the mean of the seeds
        assert full[k] == pytest.approx((one[0][k] + one[1][k]) / 2), k
        assert full["ci"][k]["lo"] <= full[k] <= full["ci"][k]["hi"], k
    # full ExAug minus each other method, per metric; Random (no training seeds) is tiled across seeds
    sig = {(d["other"], d["metric"]): d for d in res["significance_a"]}
    assert set(sig) == {(o, m) for o in ("Random", "Imitation Learning") for m in ("pga", "pcf", "j_dagger")}
    d = sig[("Imitation Learning", "pga")]
    assert not d["paired"]  # 2 seeds against 1: the seeds cannot be paired
    assert d["diff"] == pytest.approx(full["pga"] - res["table_a"][1]["pga"])
    assert d["lo"] <= d["diff"] <= d["hi"] and d["significant"] == (d["lo"] > 0 or d["hi"] < 0)
    assert sig[("Random", "pga")]["paired"] and sig[("Random", "pga")]["seeds"] == 2
    c = res["conditioning"]
    assert c["seeds"] == 2 and c["samples_contested"] >= 0 and len(c["clearance_m"]) == 2
    md = (tmp_path / "eval" / "tables.md").read_text()
    assert "Paired differences" in md and "| ExAug (full) | 2 | " in md


def test_fast_frame_reader_returns_what_zarr_returns(shards):
    from exaug.pipeline.stores import ShardStore
    from exaug.trainer.dataset import FrameReader

    store = ShardStore(shards[1])
    r = FrameReader(store.path, "data/image", store.data["image"])
    assert r.fast
    for i in (0, 7, 39):
        assert np.array_equal(r[i], np.asarray(store.data["image"][i]))
    # Uncached and cached datasets deliver identical samples, at the store's size and resized
    # (the cache holds blocks resized to the input size).
    for size in (None, (24, 16)):
        a = ShardDataset([shards[1]], seed=4, cache_mb=0, image_size=size)[3]
        b = ShardDataset([shards[1]], seed=4, cache_mb=64, image_size=size)[3]
        assert not ShardDataset([shards[1]], cache_mb=0)._block_reads
        assert ShardDataset([shards[1]], cache_mb=64)._block_reads
        assert torch.equal(a["image_c"], b["image_c"]) and torch.equal(a["image_g"], b["image_g"])
        assert size is None or tuple(a["image_c"].shape) == (3, 16, 24)


def test_ply_reader_reads_binary_triangle_meshes(tmp_path):
    from exaug.trainer.scene import read_ply_mesh

    V = np.array([[0, 0, 0], [1, 0, 0.5], [0, 2, 1]], np.float32)
    col = np.array([[255, 0, 0]] * 3, np.uint8)
    head = ("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n").encode()
    vb = b"".join(V[i].tobytes() + col[i].tobytes() for i in range(3))
    fb = np.uint8(3).tobytes() + np.array([2, 0, 1], "<i4").tobytes()
    (tmp_path / "w.ply").write_bytes(head + vb + fb)
    v, f = read_ply_mesh(tmp_path / "w.ply")
    assert np.allclose(v, V) and f.tolist() == [[2, 0, 1]]


def test_grid_query_finds_exactly_the_points_within_reach():
    from exaug.trainer.scene import Grid

    pts = np.random.default_rng(0).uniform(-5, 5, (5000, 3))
    g = Grid(pts)
    for x, y, r in ((0.3, -1.2, 1.7), (4.9, 4.9, 0.6), (-9, 0, 1.0), (0, 0, 20.0)):
        got = g.near(x, y, r)
        want = pts[np.hypot(pts[:, 0] - x, pts[:, 1] - y) < r]
        assert sorted(map(tuple, got)) == sorted(map(tuple, want))


def test_height_only_image_size_keeps_the_aspect_ratio(shards):
    ds = ShardDataset([shards[1]], length=4, image_size=24)  # 48x40 store: w = 24 * 1.2 -> 32 (multiple of 8)
    assert ds.image_size == (32, 24) and tuple(ds[0]["image_c"].shape) == (3, 24, 32)


def test_conditioning_inputs_are_scaled_reach_and_turn():
    # FCv sees r_s, w_l and the two output scales v_max dt N_s [m], w_l dt N_s [rad]: all O(1)
    # for a KITTI car (v_max 12 m/s, dt 0.025 s), where raw v_max would swamp r_s.
    torch.manual_seed(0)
    p = Policy(n_steps=4, width=0.25, hidden=16, cond="scales").eval()
    seen = []
    p.fcv[0].register_forward_hook(lambda mod, inp, out: seen.append(inp[0][:, -4:].clone()))
    one = torch.ones(2)
    p.heads(torch.randn(2, p.z_dim), 0.3 * one, 1.5 * one, 12.0 * one, 0.025 * one)
    assert torch.allclose(seen[0], torch.tensor([[0.3, 1.5, 1.2, 0.15]] * 2))
    with pytest.raises(ValueError):
        Policy(cond="bogus")


def _ramp_world(path, slope, box_at=None):
    """Overwrite a truth world with a ground ramp z = slope * x (a heightfield over the whole
    drive) and optionally one 0.4 m cube standing on the ramp at box_at = (x, y)."""
    import open3d as o3d

    xs, ys = np.linspace(-10, 30, 81), np.linspace(-20, 20, 81)
    X, Y = np.meshgrid(xs, ys, indexing="xy")
    V = np.stack([X.ravel(), Y.ravel(), slope * X.ravel()], axis=1)
    n = len(xs)
    tris = []
    for j in range(len(ys) - 1):
        for i in range(n - 1):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i, (j + 1) * n + i + 1
            tris += [[a, b, d], [a, d, c]]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(np.array(tris)))
    if box_at is not None:
        b = o3d.geometry.TriangleMesh.create_box(0.4, 0.4, 1.0)
        b.translate((box_at[0] - 0.2, box_at[1] - 0.2, slope * (box_at[0] - 0.2) - 0.05))
        mesh += b
    o3d.io.write_triangle_mesh(str(path), mesh)


def test_recorded_path_on_a_slope_is_collision_free(tmp_path):
    # The robot drives up a 15 % ramp (0.5 m of climb over the drive) with nothing else in the
    # world: the recorded path is collision-free by construction.  The body band must be
    # measured from the local ground, not from the ground under the robot at I_c (then the
    # ramp ahead rises into the band and the recorded path "collides").  A cube standing on
    # the ramp beside a later pose must still be found.
    from exaug.pipeline.stores import ShardStore

    shard = write_synthetic_shard(tmp_path / "ramp.zarr", dataset="recon", episodes=1, frames=20, size=(32, 32),
                                  rate=3.0, speed=0.6, pair_window=12, seed=3, boxes=())
    pose = np.asarray(ShardStore(shard).data["pose"][:])
    slope = 0.15
    box = (pose[15, 0] - 0.65 * np.sin(pose[15, 2]), pose[15, 1] + 0.65 * np.cos(pose[15, 2]))
    _ramp_world(tmp_path / "_truth_ramp" / "ep000" / "world.ply", slope, box_at=box)
    np.save(tmp_path / "_truth_ramp" / "ep000" / "ground_z.npy", (slope * pose[:, 0]).astype(np.float32))
    truth = TruthScenes([shard], density=400.0)
    f = 2
    wp = torch.from_numpy(relative_pose(pose[f], pose[f + 1:f + 17])).float()[None]  # the recorded path
    assert slope * (pose[f + 16, 0] - pose[f, 0]) > 0.3  # the ramp climbs past the band floor
    pts = torch.from_numpy(truth.points(0, f, reach=8.0))[None]
    valid = torch.ones(pts.shape[:2], dtype=torch.bool)
    m, _ = cylinder_mask(wp, pts, valid, torch.tensor([0.35]), BAND)
    assert not m.any(), "the recorded path on the ramp was counted as a collision"
    # the cube beside pose 15 (near face 0.45 m from the path): hit with r = 0.6, clear with 0.35
    k = 15 - f - 1
    assert cylinder_mask(wp[:, k:k + 1], pts, valid, torch.tensor([0.6]), BAND)[0].any()
    assert not cylinder_mask(wp[:, k:k + 1], pts, valid, torch.tensor([0.35]), BAND)[0].any()


def test_the_body_band_is_the_shards_own(tmp_path):
    # J_geo, t_gt and the collision checks judge a sample in the band its cloud was cut to: the
    # shard's height_band attribute, not a constant of the trainer.
    from types import SimpleNamespace

    from exaug.pipeline.errors import InputError
    from exaug.pipeline.stores import store_height_band as shard_band

    s = write_synthetic_shard(tmp_path / "b.zarr", dataset="recon", episodes=1, frames=8, size=(16, 16),
                              band=(0.3, 0.6), with_truth=False)
    x = ShardDataset([s], length=2)[0]
    assert x["band"].tolist() == pytest.approx([0.3, 0.6])
    assert ((x["cloud_points"][:, 2] >= 0.3) & (x["cloud_points"][:, 2] <= 0.6)).all()
    # A store that does not say is refused, naming the attribute (no silent default band).
    for attrs in ({}, {"height_band": [0.65, 0.2]}, {"height_band": 0.2}):
        with pytest.raises(InputError, match="height_band"):
            shard_band(SimpleNamespace(path=tmp_path / "x.zarr", attrs=attrs))


def test_evaluations_sharing_a_world_cache_sample_each_world_once(shards, monkeypatch):
    from exaug.trainer import scene

    reads = []
    real = scene.read_ply_mesh
    monkeypatch.setattr(scene, "read_ply_mesh", lambda p: reads.append(p) or real(p))
    worlds = scene.WorldCache()
    a = TruthScenes([shards[0]], density=400.0, worlds=worlds).points(0, 5, reach=3.0)
    b = TruthScenes([shards[0]], density=400.0, worlds=worlds).points(0, 5, reach=3.0)
    assert len(reads) == 1 and np.array_equal(a, b)
    TruthScenes([shards[0]], density=400.0).points(0, 5, reach=3.0)  # its own cache: reads again
    assert len(reads) == 2


def test_training_refuses_clouds_that_stop_short_of_its_collision_checks(tmp_path):
    """GS: goals up to N_p = 12 frames ahead at 0.5 m/s and 3 Hz are 2 m away; with r_s up to 1 m the
    J_geo clouds must reach 3 m.  The old cut (8 steps + 1 m = 2.33 m) under-penalised far waypoints
    of large robots, and its traversability labels leaned toward "traversable"."""
    from exaug.pipeline.errors import InputError
    from exaug.pipeline.schemas import jgeo_reach
    from exaug.trainer.dataset import ShardDataset
    from exaug.trainer.synthetic import write_synthetic_shard

    old = write_synthetic_shard(tmp_path / "old.zarr", episodes=1, frames=20, cloud_radius=8 * 0.5 / 3.0 + 1.0)
    with pytest.raises(InputError, match=r"re-render with params.render.cloud_radius >= 3\.\d\d"):
        ShardDataset([old], radius_range=(0.0, 1.0))
    ShardDataset([old], radius_range=(0.0, 0.3))  # a sampling that stays inside the cut is fine
    ok = write_synthetic_shard(tmp_path / "ok.zarr", episodes=1, frames=20, cloud_radius=jgeo_reach(12, 0.6, 3.0))
    ShardDataset([ok], radius_range=(0.0, 1.0))
