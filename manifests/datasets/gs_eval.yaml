# Held-out indoor worlds for the paper-setting Table I[a] (manifests/runs/paper.yaml): GS-like
# worlds of another seed (no policy trains on seed 100), recorded by the held-out Vizbot-role robot
# (its radius, speed and turning limit drive the route), with clutter beside the route so that
# collisions can separate methods.  The evaluation never reads these raw views: it scores the
# Vizbot camera's true views ray-cast along these trajectories (stages/truth_views.py).
# Scale knobs: synth.episodes (worlds), synth.frames (path length), synth.clutter (obstacles / 10 m).
name: gs_eval
format: gs
source: ../../out/paper/raw/gs_eval
rate: 3.0
robot: ../robots/vizbot.yaml
camera: ../cameras/theta_s_raw.yaml
image_kind: raw_dual
lens: both            # both lenses of the raw Theta S frame, side by side (front: the paper)
pair_window: 12
synth: {seed: 100, episodes: 8, frames: 40, clutter: 6.0}
