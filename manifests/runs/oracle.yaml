# The oracle check (issue 22 item 7): full ExAug, trained on shards rendered for the Vizbot's
# spherical camera from the demo's GS data, against the oracle — the same training on that
# camera's true views of the same worlds — offline (Table I[a], the paper's setting: true views of
# held-out GS worlds) and in the closed loop on held-out GS worlds.  About 20 min on 2 cores:
#   .venv/bin/exaug run manifests/runs/oracle.yaml --workers 2
# then out/oracle/eval/tables.md and out/oracle/closed_loop/*/summary.md.
name: oracle
out: ../../out/oracle
datasets:
  - ../datasets/gs_synth.yaml
target_cameras:
  - ../cameras/vizbot_spherical.yaml
depth:
  estimator: selfsup
  checkpoint: ../../models/depth_demo.pt
params:
  # workers 0: samples load in the training process; at 48 px every store fits the loader's
  # cache, and a loader process costs more than it saves on 2 cores (docs/evidence.md)
  train: {steps: 200, batch_size: 16, image_size: 48, model: {width: 0.5, hidden: 128}, workers: 0,
          checkpoint_every: 100}
experiments:
  robot: ../robots/vizbot.yaml
  table_a:
    eval_camera: ../cameras/vizbot_spherical.yaml
    eval_datasets: [../datasets/gs_eval_small.yaml]
    steps: 1000
    oracle: true
  evaluate: {samples: 256}
  closed_loop:
    robot: ../robots/vizbot.yaml
    camera: ../cameras/vizbot_spherical.yaml
    policies: [full, oracle]
    baselines: [replay]
    settings: {kinds: [gs], envs_per_kind: 2, trials: 3, route_m: {gs: 6.0}}
