# The embedded default rendered from *estimated* depth: the self-supervised checkpoint that
# `make depth-train` trains on the demo's episode stores (out/depth-train/model.pt).
#   make depth-train && make demo RUN=manifests/runs/demo_selfsup.yaml
name: demo_selfsup
out: ../../out/demo_selfsup
datasets:
  - ../datasets/gs_synth.yaml
  - ../datasets/recon_synth.yaml
  - ../datasets/kitti_synth.yaml
target_cameras:
  - ../cameras/realsense_d435i.yaml
  - ../cameras/elp_fisheye.yaml
  - ../cameras/theta_s_spherical.yaml
depth:
  estimator: selfsup
  checkpoint: ../../out/depth-train/model.pt
