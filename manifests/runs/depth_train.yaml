# What `make depth-train` trains the shipped depth checkpoint on (models/depth_demo.pt): the
# demo's three synthetic generators, more episodes, other worlds (seed 1). Only its synth and
# ingest stages run:
#   exaug run manifests/runs/depth_train.yaml --only synth --only ingest
#   exaug depth-train --preset demo --out out/depth-train
name: depth_train
out: ../../out/depth_train
datasets:
  - ../datasets/depth_train/gs_synth.yaml
  - ../datasets/depth_train/recon_synth.yaml
  - ../datasets/depth_train/kitti_synth.yaml
target_cameras:
  - ../cameras/realsense_d435i.yaml
depth:
  estimator: gt
