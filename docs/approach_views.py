"""Near-contact approach views for the closed loop's off-path policy (issue 22, docs/evidence.md
"Near-contact approach views"): GS's clouds again with a wider reach, the off-path shard rendered
with ``approach`` views, and a training config for it.

Usage: python docs/approach_views.py RUN_OUT OUT REACH MAX_ROBOT_RADIUS SHARE [CAMERA] [TRAIN_JSON]
  RUN_OUT           a finished `make demo` out (out/demo)
  OUT               a scratch folder: clouds.zarr, gs.zarr, train.json
  REACH             approach_reach [m]: the farthest an approach view's robot moves
  MAX_ROBOT_RADIUS  the clouds' max_robot_radius [m] (the demo's 1.0: the trainer then uses almost no
                    approach view; 2.5 lets it use moves up to 1.5 m)
  SHARE             approach: the share of frames whose off-path view is a near-contact pose
  CAMERA            a camera manifest to render for (default: the demo's training camera)
  TRAIN_JSON        trainer settings that replace the closed-loop off-path config's ('{"trav_probes": 4}')
Then: exaug train OUT/train.json --out OUT/policy; exaug navigate --policy OUT/policy --robot
manifests/robots/vizbot.yaml --camera manifests/cameras/vizbot_spherical.yaml --out OUT/nav --workers 2
--worlds gs --envs 4 --trials 2 --seed 7 --route-m 6
"""
import json
import sys
from pathlib import Path

import numpy as np

from exaug.pipeline.executors import make_executor
from exaug.pipeline.manifests import load_camera
from exaug.pipeline.runner import Input, run_stage
from exaug.pipeline.stores import ShardStore
from exaug.stages.clouds import CloudStage
from exaug.stages.render import RenderStage


def main(argv):
    demo, out = Path(argv[0]), Path(argv[1])
    reach, max_r, share = float(argv[2]), float(argv[3]), float(argv[4])
    camera = Path(argv[5]) if len(argv) > 5 and argv[5] else None
    extra = json.loads(argv[6]) if len(argv) > 6 else {}
    ep, dp = Input(demo / "episodes/gs.zarr"), Input(demo / "depth/gs/selfsup.zarr")
    ex = make_executor(1)
    cj = json.loads((demo / "clouds/gs/selfsup.zarr/_stage.json").read_text())
    cs = CloudStage(out / "clouds.zarr", inputs={"episodes": ep, "depth": dp},
                    params=dict(cj["params"], max_robot_radius=max_r), config=cj["config"], label="clouds:approach")
    run_stage(cs, ex, progress=False)
    rj = json.loads((demo / "shards/theta_s_spherical-offpath/gs.zarr/_stage.json").read_text())
    cfg = dict(rj["config"])
    cfg["offpath"] = dict(cfg["offpath"], approach=share, approach_reach=reach)
    if camera is not None:
        cfg.update(camera=load_camera(camera), camera_name=f"{camera.stem}-offpath")
    rs = RenderStage(out / "gs.zarr", inputs={"episodes": ep, "depth": dp, "clouds": Input(cs.out, producer=cs)},
                     params=rj["params"], config=cfg, label="render:approach")
    run_stage(rs, ex, progress=False)
    c = json.loads((demo / "train/offpath-theta_s_spherical-closed-loop/config.json").read_text())
    c.pop("out", None)
    c.update(name="offpath-approach", shards=[{"path": str(out / "gs.zarr"), "weight": 1.0, "pair_window": None}],
             **extra)
    (out / "train.json").write_text(json.dumps(c, indent=1) + "\n")
    o = np.asarray(ShardStore(rs.out).data["offpath"][:])
    print(f"approach views: {float((o[:, 0] != 0).mean()):.3f} of the frames; wrote {out / 'train.json'}")


if __name__ == "__main__":
    main(sys.argv[1:])
