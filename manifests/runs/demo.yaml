# The embedded default: three synthetic worlds in the native formats of GS, RECON and KITTI,
# ingested, given estimated depth, and rendered for the paper's three target cameras.
# The depth is the shipped self-supervised checkpoint (models/depth_demo.pt, remade by
# `make depth-train`); demo_gt.yaml is this run on the worlds' true depth.
name: demo
out: ../../out/demo
datasets:
  - ../datasets/gs_synth.yaml
  - ../datasets/recon_synth.yaml
  - ../datasets/kitti_synth.yaml
target_cameras:
  - ../cameras/realsense_d435i.yaml
  - ../cameras/elp_fisheye.yaml
  - ../cameras/theta_s_spherical.yaml
# GS keeps its front lens here (the paper's choice): at demo scale the both-lens renders cost the
# source-view trainings twice the pixels and drove worse in closed loop (docs/evidence.md, "Front
# lens against both lenses"); paper.yaml and closed_loop.yaml use both.
lens: front
depth:
  estimator: selfsup
  checkpoint: ../../models/depth_demo.pt
params:
  # workers 0: samples load in the training process; at 48 px every store fits the loader's
  # cache, and a loader process costs more than it saves on 2 cores (docs/evidence.md)
  train: {steps: 200, batch_size: 16, image_size: 48, model: {width: 0.5, hidden: 128}, workers: 0,
          checkpoint_every: 100}
# The paper's offline comparison on held-out episodes, seen by held-out cameras on a held-out
# robot (the Vizbot role): Table I[a] (spherical), Table I[c] (narrow FoV), Fig. 6.
experiments:
  robot: ../robots/vizbot.yaml
  # offpath: a row beyond the paper, full ExAug that also learns from views rendered off the
  # recorded path (lateral and yaw offsets; goal and J_geo cloud relabelled) with r_s' > r_s
  table_a: {train_camera: theta_s_spherical, eval_camera: ../cameras/vizbot_spherical.yaml, steps: 400,
            offpath: {lateral: 0.3, yaw: 0.4, probability: 0.5, radius_trav_extra: [0.0, 0.5]}}
  table_c: {train_camera: realsense_d435i, eval_camera: ../cameras/vizbot_realsense.yaml}
  # Fig. 6 probes a full-ExAug policy trained longer on a GS-heavy mixture: GS's corridors are
  # where cloud points fall inside large cylinders, the only signal that teaches r_s.
  conditioning: {radii: [0.1, 0.4, 0.7, 1.0], w_limits: [0.5, 1.0, 1.5], steps: 900,
                 dataset_weights: {gs: 1.0, recon: 0.3, kitti: 0.2}}
  evaluate: {samples: 256}
  # The DVMPC baseline (trainer/dvmpc): predictor, traversability estimator and PoliNet on GS's
  # source views, small and short enough to add about a minute to the demo.
  dvmpc: {batch_size: 8, steps: {predictor: 150, traversability: 60, policy: 120}, model: {width: 0.25}}
  # KITTI's metre-scale goals at 12 m/s dominate J_pose; the paper gives no mixing weights.
  dataset_weights: {kitti: 0.3}
  # A small closed loop (exaug.sim, Table I[b]'s shape): the Table I[a] imitation and full-ExAug
  # policies and the built-in controllers drive the held-out Vizbot through two held-out indoor
  # worlds (one with novel obstacles on its route); `make paper`-scale tables need more trials.
  closed_loop:
    robot: ../robots/vizbot.yaml
    camera: ../cameras/vizbot_spherical.yaml
    policies: [imitation, dvmpc, full, offpath]
    # the closed loop's own policies: Table I[a]'s rows trained again on the indoor data it drives
    # in, for as many steps as it needs (docs/evidence.md, GA against steps and data)
    train: {steps: 1000, datasets: [gs]}
    baselines: [replay, random]
    settings: {kinds: [gs], envs_per_kind: 2, trials: 3, route_m: {gs: 6.0}}
