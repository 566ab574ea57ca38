# GO Stanford in GNM format (`source` holds the trajectory folders). image_kind auto detects raw
# Theta S dual-fisheye frames (1280x720) versus the GNM release's cropped front fisheye.
# lens: both keeps both lenses of raw frames (cropped images hold the front lens only: it is
# kept, and the report says so); depth with a learned camera (exaug-official) needs lens: front.
name: gs_real
format: gs
source: /data/gnm/go_stanford
rate: 3.0
robot: ../../robots/turtlebot2.yaml
camera: ../../cameras/theta_s_raw.yaml
image_kind: auto
lens: both
split: train
split_dir: /data/gnm/data_splits/go_stanford
pair_window: 12
