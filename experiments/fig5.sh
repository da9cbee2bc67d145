#!/usr/bin/env bash
# Fig. 5 of the paper: DATS and RTAC at n in {1,2,4,8,16} on one task, each run trained at its
# own delay, then one plot.
#   experiments/fig5.sh TASK [extra options]
# FIG5_ROOT=DIR keeps a reduced-budget run apart from the paper-budget one.
set -euo pipefail
task=${1:?usage: experiments/fig5.sh TASK [options]}; shift
root=${FIG5_ROOT:-experiments/results/fig5_$task}
mkdir -p "$root"
dirs=()
for algo in dats rtac; do
  for n in 1 2 4 8 16; do
    dir=$root/$algo-d$n
    dirs+=("$dir")
    if [[ -f $dir/checkpoint.msgpack ]]; then dats-jax train --resume "$dir"
    else dats-jax train --algo $algo --env "$task" --delay "$n" --preset paper --out "$dir" "$@"; fi
  done
done
dats-jax plot "${dirs[@]}" --out "$root.png" --title "$task: DATS and RTAC across delays (Fig. 5)"
