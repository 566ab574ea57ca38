#!/bin/bash
# The closed loop's fixes, one at a time (issue 22): the navigator's localisation rule and the input
# mask on one trained policy, and the training additions (off-path views, traversability negatives)
# as the demo's own "full" and "offpath" rows and both trained again with traversability probes
# (trav_probes: 4), all driven through the same worlds.
#
# Usage: docs/closed_loop_ablations.sh RUN_OUT OUT [exaug navigate options...]
#   RUN_OUT  a finished `make demo` out (out/demo): its closed-loop policies are
#            train/full-theta_s_spherical-closed-loop and train/offpath-theta_s_spherical-closed-loop
#   OUT      a scratch folder, one trial set per variant
# The README's table: docs/closed_loop_ablations.sh out/demo out/ablations --worlds gs --envs 4 --trials 2
#   --seed 7 --route-m 6   (worlds the demo never drove in; every other one with novel obstacles)
# Prints one markdown row per variant: GA / CF over the no-obstacle trials, and over all trials.
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: $0 RUN_OUT OUT [navigate options...]" >&2; exit 2; }
run=$1; out=$2; shift 2
EXAUG=${EXAUG:-.venv/bin/exaug}
full=$run/train/full-theta_s_spherical-closed-loop
off=$run/train/offpath-theta_s_spherical-closed-loop
nav() {  # folder, row label, policy, navigate options
  local dir=$1 name=$2 pol=$3; shift 3
  $EXAUG navigate --policy "$pol" --robot manifests/robots/vizbot.yaml \
    --camera manifests/cameras/vizbot_spherical.yaml --out "$out/$dir" --workers 2 "$@" > "$out/$dir.log" 2>&1
  printf '| %s | %s | %s |\n' "$name" "$(grep -E '\| (no_obstacles|all) ' "$out/$dir.log" |
    awk -F'|' '{printf "%s: GA %s, CF %s; ", $5, $7, $8}')" \
    "$(grep -o 'Traversability: .*' "$out/$dir.log" | head -1 | cut -c17-)"
}
mkdir -p "$out"
echo "| variant | closed loop (trials: GA, CF) | t_1 against contact |"
echo "|---|---|---|"
nav default "full: localisation confirmed, mask on (the defaults)" "$full" "$@"
nav paper "full: localisation paper (Algorithm 1 as written)" "$full" --localisation paper "$@"
nav next "full: localisation next" "$full" --localisation next "$@"
nav nomask "full: no input mask" "$full" --no-mask "$@"
nav offpath "off-path views and r_s' negatives in training" "$off" "$@"
nav backoff "full: back-off 0.1 m/s when t_1 <= 0.1" "$full" --backoff 0.1 "$@"
# traversability probes (trav_probes: 4): a closed-loop policy trained again, same config
PY=${PY:-.venv/bin/python}
retrain() {  # run folder of the policy, name of the retrained one
  $PY - "$1/config.json" "$out/$2.json" "$2" <<'PYEOF'
import json, sys
c = json.load(open(sys.argv[1]))
c.pop("out", None)
c.update(name=sys.argv[3], trav_probes=4)
json.dump(c, open(sys.argv[2], "w"), indent=1)
PYEOF
  $EXAUG train "$out/$2.json" --out "$out/$2" > "$out/$2.log" 2>&1
}
retrain "$full" full-probes
nav probes "full + trav_probes 4, back-off 0.1 m/s" "$out/full-probes" --backoff 0.1 "$@"
retrain "$off" offpath-probes
nav offpath-probes "off-path + trav_probes 4, back-off 0.1 m/s" "$out/offpath-probes" \
  --backoff 0.1 "$@"
