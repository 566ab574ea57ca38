# Held-out off-road worlds for the paper-setting Table I[a] (manifests/runs/paper.yaml): RECON-like
# worlds of another seed (no policy trains on seed 100), recorded by the held-out Vizbot-role robot,
# with clutter beside the trail.  Only the Vizbot camera's true views along these trajectories are
# scored (stages/truth_views.py).  Scale knobs: synth.episodes, synth.frames, synth.clutter.
name: recon_eval
format: recon
source: ../../out/paper/raw/recon_eval
rate: 4.0
robot: ../robots/vizbot.yaml
camera: ../cameras/recon_elp_640.yaml
pair_window: 12
synth: {seed: 100, episodes: 8, frames: 40, clutter: 6.0}
