#!/usr/bin/env bash
# Beyond the paper: DATS when the observations are late too (observation delay k on top of the
# action delay n), against the same total delay as an action delay only (n = 3, k = 0) and the
# delay-blind agent and W-PETS (its augmented state carries the lag); one plot on an env-steps
# axis.
#   experiments/obs_delay.sh TASK [extra dats-jax train options, e.g. --preset quick --seeds 3]
# Writes experiments/results/obs_delay_TASK/{dats-d1-k0,dats-d1-k1,...}/ and .png
# (OBS_ROOT=DIR writes elsewhere). A piece whose checkpoint is on disk is resumed, not rerun.
set -euo pipefail
task=${1:?usage: experiments/obs_delay.sh TASK [options]}; shift
root=${OBS_ROOT:-experiments/results/obs_delay_$task}
mkdir -p "$root"
dirs=()
for run in dats:1:0 dats:1:1 dats:1:2 dats:1:4 dats:3:0 pets-blind:1:2 wpets:1:2; do
  IFS=: read -r algo n k <<< "$run"
  dir=$root/$algo-d$n-k$k
  dirs+=("$dir")
  if [[ -f $dir/checkpoint.msgpack ]]; then
    dats-jax train --resume "$dir"
  else
    dats-jax train --algo "$algo" --env "$task" --delay "$n" --obs-delay "$k" --preset paper \
      --out "$dir" "$@"
  fi
done
dats-jax plot "${dirs[@]}" --out "$root.png" \
  --title "$task: late observations (n action, k observation delay)"
