#!/usr/bin/env bash
# Fig. 3 of the paper: SAC (n=0), PETS (n=0), PETS (n=1, delay-blind), W-PETS (n=1) and DATS
# (n=1) on one task, then one plot on an env-steps axis.
#   experiments/fig3.sh TASK [extra dats-jax train options, e.g. --seeds 10 --trials 20]
# Writes experiments/results/fig3_TASK/{sac-d0,pets-d0,pets-blind-d1,wpets-d1,dats-d1}/ and .png
set -euo pipefail
task=${1:?usage: experiments/fig3.sh TASK [options]}; shift
root=${FIG3_ROOT:-experiments/results/fig3_$task}
mkdir -p "$root"
for run in sac:0 pets:0 pets-blind:1 wpets:1 dats:1; do
  algo=${run%%:*}; delay=${run##*:}
  dir=$root/$algo-d$delay
  if [[ -f $dir/checkpoint.msgpack ]]; then
    dats-jax train --resume "$dir"            # continue an interrupted piece
  else
    dats-jax train --algo "$algo" --env "$task" --delay "$delay" --preset paper --out "$dir" "$@"
  fi
done
dats-jax plot "$root"/sac-d0 "$root"/pets-d0 "$root"/pets-blind-d1 "$root"/wpets-d1 "$root"/dats-d1 \
  --out "$root.png" --title "$task (paper Fig. 3)"
