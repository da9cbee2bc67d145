#!/usr/bin/env bash
# Fig. 5 of the paper, the DATS half: DATS at n in {1,2,4,8,16} on one task (RTAC joins with
# issue 6). Each run trains its own model at its own delay.
#   experiments/fig5.sh TASK [extra options]
set -euo pipefail
task=${1:?usage: experiments/fig5.sh TASK [options]}; shift
root=experiments/results/fig5_$task
mkdir -p "$root"
dirs=()
for n in 1 2 4 8 16; do
  dir=$root/dats-d$n
  dirs+=("$dir")
  if [[ -f $dir/checkpoint.msgpack ]]; then dats-jax train --resume "$dir"
  else dats-jax train --algo dats --env "$task" --delay "$n" --preset paper --out "$dir" "$@"; fi
done
dats-jax plot "${dirs[@]}" --out "$root.png" --title "$task: DATS across delays (paper Fig. 5)"
