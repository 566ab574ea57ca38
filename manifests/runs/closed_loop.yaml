# The paper's closed-loop experiments (`make closed-loop`): Table I[b] (camera types, indoor and
# outdoor), Table II (camera height), Fig. 5 (robot conditioning in the gap world) and the new
# robots, on the demo's embedded worlds (the same datasets, depth and training settings as
# demo.yaml; its own output folder). Sized for ~20-30 min on 2 cores: a few trials per row, so
# its numbers are noisy (`make paper`, manifests/runs/paper.yaml, is the 3-seed evidence run).
name: closed-loop
out: ../../out/closed-loop
datasets:
  - ../datasets/gs_synth.yaml
  - ../datasets/recon_synth.yaml
  - ../datasets/kitti_synth.yaml
target_cameras:
  # Table I[b]'s three camera types, at the paper's target pose
  - ../cameras/realsense_d435i.yaml
  - ../cameras/elp_fisheye.yaml
  - ../cameras/theta_s_spherical.yaml
  # Table II: the robot's own spherical camera at each height (ExAug trains one policy per height)
  - ../cameras/vizbot_theta_low.yaml
  - ../cameras/vizbot_theta_high.yaml
depth:
  estimator: selfsup
  checkpoint: ../../models/depth_demo.pt
params:
  # workers 0: samples load in the training process; at 48 px every store fits the loader's
  # cache, and a loader process costs more than it saves on 2 cores (docs/evidence.md)
  train: {steps: 400, batch_size: 16, image_size: 48, model: {width: 0.5, hidden: 128}, workers: 0,
          checkpoint_every: 100}
  # KITTI's metre-scale goals at 12 m/s dominate J_pose (as in demo.yaml)
experiments:
  robot: ../robots/vizbot.yaml
  dataset_weights: {kitti: 0.3}
  # The DVMPC baseline (trainer/dvmpc) on GS's raw views, demo-sized (about 1-2 min to train);
  # it drives the spherical rows of Table I[b] and both heights of Table II, as in the paper.
  dvmpc: {batch_size: 8, steps: {predictor: 150, traversability: 60, policy: 120}, model: {width: 0.25}}
  closed_loops:
    # Table I[b]: ExAug trained for each camera type drives the Vizbot-role robot carrying that
    # camera (mounted 0.55 m high, where no training target is), against imitation learning
    # (GS raw views, as the paper) and the random controller; one novel-obstacle world per kind.
    table_b:
      table: cameras
      robot: ../robots/vizbot.yaml
      baselines: [random]
      settings: {kinds: [gs, recon], envs_per_kind: 2, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      pairs:
        - {label: spherical, camera: ../cameras/vizbot_spherical.yaml,
           policies: {exaug: full@theta_s_spherical, imitation: imitation, dvmpc: dvmpc}}
        - {label: wide FoV, camera: ../cameras/vizbot_elp.yaml,
           policies: {exaug: full@elp_fisheye, imitation: imitation}}
        - {label: narrow FoV, camera: ../cameras/vizbot_realsense.yaml,
           policies: {exaug: full@realsense_d435i, imitation: imitation}}
    # Table II: the camera at 0.3 m and 0.6 m; ExAug trained for that height against ExAug
    # trained for the other one (it never saw this height).
    table_ii:
      table: heights
      robot: ../robots/vizbot.yaml
      settings: {kinds: [gs, recon], envs_per_kind: 2, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      pairs:
        - {name: high, label: High (0.6m), camera: ../cameras/vizbot_theta_high.yaml,
           policies: {exaug: full@vizbot_theta_high, other_height: full@vizbot_theta_low, dvmpc: dvmpc}}
        - {name: low, label: Low (0.3m), camera: ../cameras/vizbot_theta_low.yaml,
           policies: {exaug: full@vizbot_theta_low, other_height: full@vizbot_theta_high, dvmpc: dvmpc}}
    # Fig. 5: one policy, told r_s = 0.2 vs 1.0 and a low vs high ω_l, through the gap world
    # (a 1.1 m gap on the route, a 3 m way round).
    fig5:
      table: conditioning
      robot: ../robots/vizbot.yaml
      settings: {trials: 1}
      pairs:
        - label: Vizbot, spherical
          camera: ../cameras/vizbot_spherical.yaml
          policies: {rs_0.2: full@theta_s_spherical, rs_1.0: full@theta_s_spherical,
                     wl_0.3: full@theta_s_spherical, wl_1.0: full@theta_s_spherical}
          conditions: {rs_0.2: {radius: 0.2}, rs_1.0: {radius: 1.0}, wl_0.3: {w_limit: 0.3},
                       wl_1.0: {w_limit: 1.0}}
    # New robots: a LoCoBot-like robot (Kobuki base, RealSense at 0.6 m) and a double-size Vizbot.
    new_robots:
      table: robots
      baselines: [random]
      settings: {kinds: [gs, recon], envs_per_kind: 2, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      pairs:
        - {name: locobot, label: LoCoBot-like, robot: ../robots/locobot.yaml,
           camera: ../cameras/locobot_realsense.yaml, policies: {exaug: full@realsense_d435i}}
        - {name: vizbot_double, label: double-size Vizbot, robot: ../robots/vizbot_double.yaml,
           camera: ../cameras/vizbot_double_spherical.yaml, policies: {exaug: full@theta_s_spherical}}
