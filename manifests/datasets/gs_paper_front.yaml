# gs_paper.yaml's dataset (the same synthesised raw frames in `source`) with the front lens only, as
# the paper: the both-lenses ablation of manifests/runs/paper_front.yaml.
name: gs
format: gs
source: ../../out/paper/raw/gs
rate: 3.0
robot: ../robots/turtlebot2.yaml
camera: ../cameras/theta_s_raw.yaml
image_kind: raw_dual
lens: front
pair_window: 12
synth: {seed: 0, episodes: 16, frames: 60}
