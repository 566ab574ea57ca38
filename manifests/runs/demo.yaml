# The embedded default: three synthetic worlds in the native formats of GS, RECON and KITTI,
# ingested, given depth, and rendered for the paper's three target cameras.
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
depth:
  estimator: gt
