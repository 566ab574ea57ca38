# GO Stanford in GNM format (`source` holds the trajectory folders). image_kind auto detects raw
# Theta S dual-fisheye frames (1280x720) versus the GNM release's cropped front fisheye.
name: gs_real
format: gs
source: /data/gnm/go_stanford
rate: 3.0
robot: ../../robots/turtlebot2.yaml
camera: ../../cameras/theta_s_raw.yaml
image_kind: auto
lens: front
split: train
split_dir: /data/gnm/data_splits/go_stanford
pair_window: 12
