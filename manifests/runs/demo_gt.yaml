# The embedded default (demo.yaml) on the synthetic worlds' true depth instead of estimated
# depth: what the estimated-depth demo is measured against.
#   make demo RUN=manifests/runs/demo_gt.yaml
name: demo_gt
out: ../../out/demo_gt
datasets:
  - ../datasets/gs_synth.yaml
  - ../datasets/recon_synth.yaml
  - ../datasets/kitti_synth.yaml
# GS keeps its front lens here (the paper's choice): at demo scale the both-lens renders cost the
# source-view trainings twice the pixels and drove worse in closed loop (docs/evidence.md, "Front
# lens against both lenses"); paper.yaml and closed_loop.yaml use both.
lens: front
target_cameras:
  - ../cameras/realsense_d435i.yaml
  - ../cameras/elp_fisheye.yaml
  - ../cameras/theta_s_spherical.yaml
depth:
  estimator: gt
params:
  # workers 0: samples load in the training process; at 48 px every store fits the loader's
  # cache, and a loader process costs more than it saves on 2 cores (docs/evidence.md)
  train: {steps: 200, batch_size: 16, image_size: 48, model: {width: 0.5, hidden: 128}, workers: 0,
          checkpoint_every: 100}
# The paper's offline comparison on held-out episodes, seen by held-out cameras on a held-out
# robot (the Vizbot role): Table I[a] (spherical), Table I[c] (narrow FoV), Fig. 6.
experiments:
  robot: ../robots/vizbot.yaml
  table_a: {train_camera: theta_s_spherical, eval_camera: ../cameras/vizbot_spherical.yaml, steps: 400}
  table_c: {train_camera: realsense_d435i, eval_camera: ../cameras/vizbot_realsense.yaml}
  # Fig. 6 probes a full-ExAug policy trained longer on a GS-heavy mixture: GS's corridors are
  # where cloud points fall inside large cylinders, the only signal that teaches r_s.
  conditioning: {radii: [0.1, 0.4, 0.7, 1.0], w_limits: [0.5, 1.0, 1.5], steps: 900,
                 dataset_weights: {gs: 1.0, recon: 0.3, kitti: 0.2}}
  evaluate: {samples: 256}
  # KITTI's metre-scale goals at 12 m/s dominate J_pose; the paper gives no mixing weights.
  dataset_weights: {kitti: 0.3}
