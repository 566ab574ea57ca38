# The scale table's measurement (`make scale`, exaug scale): the evidence run's three training
# datasets (GS and RECON 16 x 60 frames, KITTI 4 x 80: 2240 frames, 256-frame partitions) through
# ingest, self-supervised depth, clouds and the paper's three target cameras, once per worker
# count; `exaug scale` writes into its own --out and extrapolates to RECON + GS + KITTI.
# The worlds are the evidence run's (out/paper/raw): cache hits after `make paper`, else
# synthesised first (not measured).
name: scale
out: ../../out/scale
datasets:
  - ../datasets/gs_paper.yaml
  - ../datasets/recon_paper.yaml
  - ../datasets/kitti_paper.yaml
target_cameras:
  - ../cameras/realsense_d435i.yaml
  - ../cameras/elp_fisheye.yaml
  - ../cameras/theta_s_spherical.yaml
depth:
  estimator: selfsup
  checkpoint: ../../models/depth_demo.pt
