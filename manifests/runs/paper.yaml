# The paper's experiments at the largest scale that fits about 3 hours on 2 cores (`make paper`):
# Table I[a] and I[c] in the paper's offline setting, the conditioning probe (Fig. 6), and the
# closed-loop tables (Table I[b]'s three camera types, Table II, Fig. 5, the new robots), every
# trained method with 3 seeds,
# every table with 95 % bootstrap intervals (trainer/stats.py).  `make paper` copies the tables,
# plots and closed-loop summary to results/paper/ with the commit and command that made them.
#
# The offline setting: Table I[a] is scored on the held-out Vizbot-role robot's own recordings,
# i.e. its camera's true views ray-cast along held-out trajectories in held-out worlds
# (../datasets/gs_eval.yaml, recon_eval.yaml: seed 100, clutter beside the paths).  ExAug (full,
# wo geo. loss) trains on shards rendered for that camera (vizbot_spherical); imitation learning
# and "wo data aug." train on the source views; DVMPC on GS's source views.
#
# Scale knobs, all here or one file away:
#   training data     ../datasets/*_paper.yaml synth.episodes / synth.frames
#   evaluation data   ../datasets/*_eval.yaml synth.episodes / frames / clutter
#   seeds             experiments.seeds
#   training          experiments.table_a.steps (Table I[a] and the closed-loop policies),
#                     params.train.steps (Table I[c]'s subsets)
#   evaluation        experiments.evaluate.samples; closed_loops.*.settings (worlds, trials)
#   a GPU             exaug run manifests/runs/paper.yaml --device cuda (depth, render, training)
# At this size it takes 78 min of stage time on a 2-core AMD EPYC (results/paper/provenance.json).
name: paper
out: ../../out/paper
datasets:
  - ../datasets/gs_paper.yaml
  - ../datasets/recon_paper.yaml
  - ../datasets/kitti_paper.yaml
target_cameras:
  # ExAug's training camera is the evaluation camera in every experiment: Table I[a]'s and Table
  # I[b]'s three camera types on the Vizbot (0.55 m), Table II's two heights, the new robots' own
  - ../cameras/vizbot_spherical.yaml
  - ../cameras/vizbot_elp.yaml
  - ../cameras/vizbot_realsense.yaml
  - ../cameras/vizbot_theta_high.yaml
  - ../cameras/vizbot_theta_low.yaml
  - ../cameras/locobot_realsense.yaml
  - ../cameras/vizbot_double_spherical.yaml
depth:
  estimator: selfsup
  checkpoint: ../../models/depth_demo.pt
params:
  # workers 0: samples load in the training process; at 48 px every store fits the loader's
  # cache, and a loader process costs more than it saves on 2 cores (docs/evidence.md)
  train: {steps: 200, batch_size: 16, image_size: 48, model: {width: 0.5, hidden: 128}, workers: 0,
          checkpoint_every: 100}
  # back-project up to 82 deg off a lens's axis (default 80): with both GS lenses the renders then
  # cover 0.771 of the Vizbot spherical camera's image (0.724 at 80); the renders' PSNR over their
  # filled pixels is the same (26.12 against 26.10 dB), the added rim pixels 23.2 dB (docs/evidence.md)
  render: {max_incidence_deg: 82}
experiments:
  robot: ../robots/vizbot.yaml
  seeds: 3
  table_a:
    eval_camera: ../cameras/vizbot_spherical.yaml
    eval_datasets: [../datasets/gs_eval.yaml, ../datasets/recon_eval.yaml]
    steps: 500
    # beyond the paper: full ExAug that also learns from off-path views (see demo.yaml)
    offpath: {lateral: 0.3, yaw: 0.4, probability: 0.5, radius_trav_extra: [0.0, 0.5]}
    # the bound augmentation can reach: full ExAug trained on vizbot_spherical's true views of the
    # training worlds (ray-cast), same steps and settings
    oracle: true
  # Table I[c] in the paper's setting too: full ExAug per training-dataset subset, on the true views
  table_c: {train_camera: vizbot_spherical, eval_camera: ../cameras/vizbot_spherical.yaml, true_views: true}
  # Fig. 6: Table I[a]'s full ExAug (every seed) swept over r_s and w_l on the true views
  conditioning: {radii: [0.1, 0.4, 0.7, 1.0], w_limits: [0.5, 1.0, 1.5]}
  evaluate: {samples: 512}
  dvmpc: {batch_size: 8, steps: {predictor: 200, traversability: 80, policy: 160}, model: {width: 0.25}}
  # KITTI's metre-scale goals at 12 m/s dominate J_pose (as in demo.yaml)
  dataset_weights: {kitti: 0.3}
  closed_loops:
    # Table I[b], spherical row: ExAug trained for the Vizbot's camera drives the Vizbot carrying it,
    # against ExAug wo data aug., imitation learning and DVMPC (GS raw views, as the paper) and the
    # random controller; novel obstacles in every other world.
    table_b:
      table: cameras
      robot: ../robots/vizbot.yaml
      baselines: [random]
      settings: {kinds: [gs, recon], envs_per_kind: 3, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      # the learned rows trained again for the closed loop, on the world kinds it drives in (Table I[a]'s
      # 500-step mixture with KITTI does not drive indoors: docs/evidence.md, GA against steps and data)
      train: {steps: 1000, datasets: [gs, recon]}
      pairs:
        - {label: spherical, camera: ../cameras/vizbot_spherical.yaml,
           policies: {exaug: full@vizbot_spherical, no_aug: no-aug, imitation: imitation, dvmpc: dvmpc,
                      oracle: oracle@vizbot_spherical}}
        # Wide and narrow FoV: ExAug trained for the ELP fisheye / the RealSense at the Vizbot's
        # mount drives the Vizbot carrying it, against imitation learning (GS raw views)
        - {label: wide FoV, camera: ../cameras/vizbot_elp.yaml,
           policies: {exaug: full@vizbot_elp, imitation: imitation}}
        - {label: narrow FoV, camera: ../cameras/vizbot_realsense.yaml,
           policies: {exaug: full@vizbot_realsense, imitation: imitation}}
    # Table II: the spherical camera at 0.6 m and 0.3 m; ExAug trained for that height against
    # ExAug trained for the other one (it never saw this height) and DVMPC.
    table_ii:
      table: heights
      robot: ../robots/vizbot.yaml
      settings: {kinds: [gs, recon], envs_per_kind: 3, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      train: {steps: 1000, datasets: [gs, recon]}
      pairs:
        - {name: high, label: High (0.6m), camera: ../cameras/vizbot_theta_high.yaml,
           policies: {exaug: full@vizbot_theta_high, other_height: full@vizbot_theta_low, dvmpc: dvmpc}}
        - {name: low, label: Low (0.3m), camera: ../cameras/vizbot_theta_low.yaml,
           policies: {exaug: full@vizbot_theta_low, other_height: full@vizbot_theta_high, dvmpc: dvmpc}}
    # Fig. 5: Table I[a]'s full ExAug (every seed) told r_s = 0.2 vs 1.0 and a low vs high ω_l,
    # through the gap world (a 1.1 m gap on the route, a 3 m way round).
    fig5:
      table: conditioning
      robot: ../robots/vizbot.yaml
      settings: {trials: 2}
      pairs:
        - label: Vizbot, spherical
          camera: ../cameras/vizbot_spherical.yaml
          policies: {rs_0.2: full@vizbot_spherical, rs_1.0: full@vizbot_spherical,
                     wl_0.3: full@vizbot_spherical, wl_1.0: full@vizbot_spherical}
          conditions: {rs_0.2: {radius: 0.2}, rs_1.0: {radius: 1.0}, wl_0.3: {w_limit: 0.3},
                       wl_1.0: {w_limit: 1.0}}
    # New robots: a LoCoBot-like robot (Kobuki base, RealSense at 0.6 m) and a double-size Vizbot,
    # each driven by ExAug trained for its own camera and told its own radius and turning limit.
    new_robots:
      table: robots
      baselines: [random]
      settings: {kinds: [gs, recon], envs_per_kind: 3, trials: 1, route_m: {gs: 6.0, recon: 10.0}}
      train: {steps: 1000, datasets: [gs, recon]}
      pairs:
        - {name: locobot, label: LoCoBot-like, robot: ../robots/locobot.yaml,
           camera: ../cameras/locobot_realsense.yaml, policies: {exaug: full@locobot_realsense}}
        - {name: vizbot_double, label: double-size Vizbot, robot: ../robots/vizbot_double.yaml,
           camera: ../cameras/vizbot_double_spherical.yaml, policies: {exaug: full@vizbot_double_spherical}}
