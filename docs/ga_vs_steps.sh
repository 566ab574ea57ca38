#!/bin/bash
# Closed-loop GA against training steps: the "GA against steps and data" figures of docs/evidence.md.
#
# Usage: docs/ga_vs_steps.sh TRAIN_CONFIG OUT [exaug navigate options...]
#   TRAIN_CONFIG  an `exaug train` config (e.g. a finished run's train/<policy>/config.json with
#                 its `out` removed and `steps`, `checkpoint_every` set to the curve's range)
#   OUT           a scratch folder: OUT/train (the run), OUT/s<step>/{policy,nav,log} per checkpoint
# The figures of docs/evidence.md: a full-ExAug config on theta_s_spherical GS shards (16 x 60 or 3 x 40
# frames), steps 2000-3000, checkpoint_every 500, then
#   --worlds gs --envs 2 --trials 3 --route-m 6    (and --seed 7 --envs 4 for other worlds)
# Prints one line per checkpoint: step, then GA / CF / TC over all trials and the no-obstacle ones.
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: $0 TRAIN_CONFIG OUT [navigate options...]" >&2; exit 2; }
cfg=$1; out=$2; shift 2
EXAUG=${EXAUG:-.venv/bin/exaug}
$EXAUG train "$cfg" --out "$out/train" > "$out.train.log" 2>&1
for ck in "$out"/train/checkpoints/step_*.pt; do
  s=$(basename "$ck" .pt | sed 's/^step_0*//')
  d=$out/s$s
  mkdir -p "$d/policy"
  # a checkpoint holds what model.pt holds (and the optimiser): a run folder of that step
  cp "$ck" "$d/policy/model.pt"
  cp "$out/train/mask.png" "$d/policy/" 2>/dev/null || true
  $EXAUG navigate --policy "$d/policy" --robot manifests/robots/vizbot.yaml \
    --camera manifests/cameras/vizbot_spherical.yaml --out "$d/nav" --workers 2 "$@" > "$d/log" 2>&1
  echo "$s $(grep -E '\| (all|no_obstacles) ' "$d/log" | awk -F'|' '{printf "%s GA=%s CF=%s TC=%s; ", $5, $7, $8, $9}')"
done
