# The both-lenses ablation of the evidence run (`make paper-front`, after `make paper`): paper.yaml's
# Table I[a] and its closed loop's spherical ExAug row with GS's front lens only (the paper's
# ingest), on the same synthesised frames (gs_paper_front.yaml reads out/paper/raw/gs), the same
# held-out evaluation data and worlds, the same steps and seeds.  Against results/paper/ it says
# what both lenses change, offline and in closed loop.
name: paper-front
out: ../../out/paper-front
datasets:
  - ../datasets/gs_paper_front.yaml
  - ../datasets/recon_paper.yaml
  - ../datasets/kitti_paper.yaml
target_cameras:
  - ../cameras/vizbot_spherical.yaml
depth:
  estimator: selfsup
  checkpoint: ../../models/depth_demo.pt
params:
  train: {steps: 200, batch_size: 16, image_size: 48, model: {width: 0.5, hidden: 128}, workers: 0,
          checkpoint_every: 100}
  render: {max_incidence_deg: 82}
experiments:
  robot: ../robots/vizbot.yaml
  seeds: 3
  table_a:
    eval_camera: ../cameras/vizbot_spherical.yaml
    eval_datasets: [../datasets/gs_eval.yaml, ../datasets/recon_eval.yaml]
    steps: 500
  evaluate: {samples: 512}
  dvmpc: {batch_size: 8, steps: {predictor: 200, traversability: 80, policy: 160}, model: {width: 0.25}}
  dataset_weights: {kitti: 0.3}
  closed_loops:
    table_b:
      table: cameras
      robot: ../robots/vizbot.yaml
      settings: {kinds: [gs, recon], envs_per_kind: 3, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      train: {steps: 1000, datasets: [gs, recon]}
      pairs:
        - {label: spherical, camera: ../cameras/vizbot_spherical.yaml,
           policies: {exaug: full@vizbot_spherical, imitation: imitation}}
