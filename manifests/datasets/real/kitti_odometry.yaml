# A real KITTI odometry copy. Point `source` at the folder that holds `sequences/` and `poses/`
# (the devkit's `dataset/`), then list this file in a run manifest.
name: kitti_real
format: kitti
source: /data/kitti/dataset
robot: ../../robots/kitti_car.yaml
camera: ../../cameras/kitti_00_cam2.yaml   # ingest reads each sequence's own calib.txt for intrinsics
sequences: ["00", "05", "08"]
pair_window: 2
