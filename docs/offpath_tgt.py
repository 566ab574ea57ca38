"""t_gt = 0 fraction in training batches: paper sampling vs off-path vs off-path + r_s' > r_s.

Usage: python docs/offpath_tgt.py RUN_OUT [STEPS]; RUN_OUT holds the finished run of a manifest with
datasets [gs_synth.yaml], target_cameras [theta_s_spherical.yaml], depth {estimator: gt}."""
import json
import sys
import time
from pathlib import Path

import torch

from exaug.pipeline.manifests import load_camera, shipped_manifest
from exaug.pipeline.runner import Input, run_stage
from exaug.stages.render import RenderStage
from exaug.trainer.dataset import ShardDataset, collate
from exaug.trainer.loading import load_policy
from exaug.trainer.objective import traversability_gt
from exaug.trainer.policy import policy_inputs
from exaug.trainer.train import train

torch.set_num_threads(1)
M = Path(sys.argv[1])  # the folder of `exaug run` on a gs + theta_s_spherical manifest (gt depth)
base = M / "shards/theta_s_spherical/gs.zarr"
cam = load_camera(shipped_manifest("cameras", "theta_s_spherical.yaml"))
off = M / "shards/theta_s_spherical-offpath/gs.zarr"
if not (off / "_stage.json").exists():
    rs = RenderStage(off, inputs={"episodes": Input(M / "episodes/gs.zarr"), "depth": Input(M / "depth/gs/gt.zarr"),
                                  "clouds": Input(M / "clouds/gs/gt.zarr")}, params={},
                     config={"camera": cam, "camera_name": "theta_s_spherical-offpath",
                             "offpath": {"lateral": 0.3, "yaw": 0.4, "seed": 0}})
    t0 = time.time()
    run_stage(rs, progress=False)
    print("offpath render", time.time() - t0, "s")
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 150
common = {"steps": steps, "batch_size": 16, "image_size": 48, "model": {"width": 0.5, "hidden": 128}, "workers": 0,
          "checkpoint_every": 1000, "log_every": 50}
runs = {}
for name, extra in (("paper", {}), ("offpath", {"offpath": 0.5, "radius_trav_extra": [0.0, 0.5]})):
    out = M / f"train_{name}"
    runs[name] = train({**common, "variant": "full", "shards": [str(off)], **extra}, run_dir=out, progress=False)
res = {}
for pol_name in runs:
    model, cfg = load_policy(M / f"train_{pol_name}")
    model.eval()
    for setting, kw in (("paper", {}), ("offpath 0.5", {"offpath": 0.5}),
                        ("r_s' + U(0, 0.5)", {"radius_trav_extra": (0.0, 0.5)}),
                        ("offpath 0.5 + r_s' + U(0, 0.5)", {"offpath": 0.5, "radius_trav_extra": (0.0, 0.5)})):
        ds = ShardDataset([off], n_steps=8, length=512, seed=7, split="train", image_size=48, **kw)
        b = collate([ds[i] for i in range(512)])
        with torch.no_grad():
            o = model(**policy_inputs(b))
        r_t = b.get("radius_trav", b["radius"])
        tg = traversability_gt(o["waypoints"], b["cloud_points"], b["cloud_valid"], r_t, b["band"])
        t = torch.linspace(1 / 8, 1, 8)
        wp = b["goal_pose"][:, None, :] * t[None, :, None]
        tg_o = traversability_gt(wp, b["cloud_points"], b["cloud_valid"], r_t, b["band"])
        # robot of the evaluation (Vizbot r_s = r_s' = 0.35) for comparison with the issue's 0.7 %
        r35 = torch.full_like(b["radius"], 0.35)
        tg35 = traversability_gt(o["waypoints"], b["cloud_points"], b["cloud_valid"], r35, b["band"])
        res[f"{pol_name} policy | {setting}"] = {
            "tgt0_waypoints": float(1 - tg.mean()), "tgt0_samples_any": float((tg.min(1).values == 0).float().mean()),
            "tgt0_straight_to_goal": float(1 - tg_o.mean()), "tgt0_waypoints_rs0.35": float(1 - tg35.mean()),
            "offpath_share": float((b["offpath"].abs().sum(1) > 0).float().mean())}
        print(pol_name, "|", setting, {k: round(v, 4) for k, v in res[f"{pol_name} policy | {setting}"].items()}, flush=True)
(M / "tgt.json").write_text(json.dumps(res, indent=1))
