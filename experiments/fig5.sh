#!/usr/bin/env bash
# Fig. 5 of the paper: DATS and RTAC at n in {1,2,4,8,16} on one task, each run trained at its
# own delay, then one plot.
#   experiments/fig5.sh TASK [extra options]
# FIG5_ROOT=DIR keeps a reduced-budget run apart from the paper-budget one.
set -euo pipefail
task=${1:?usage: experiments/fig5.sh TASK [options]}; shift
root=${FIG5_ROOT:-experiments/results/fig5_$task}
mkdir -p "$root"
# DATS: one delay sweep (all five delays vmapped in one computation, by_delay/nN per delay).
sweep=$root/dats-sweep
if [[ -f $sweep/checkpoint.msgpack ]]; then dats-jax train --resume "$sweep"
else dats-jax train --algo dats --env "$task" --delays 1 2 4 8 16 --preset paper --out "$sweep" "$@"; fi
dirs=()
for n in 1 2 4 8 16; do dirs+=("$sweep/by_delay/n$n"); done
# RTAC learns on a state of fixed delay: one run per delay.
for n in 1 2 4 8 16; do
  dir=$root/rtac-d$n
  dirs+=("$dir")
  if [[ -f $dir/checkpoint.msgpack ]]; then dats-jax train --resume "$dir"
  else dats-jax train --algo rtac --env "$task" --delay "$n" --preset paper --out "$dir" "$@"; fi
done
dats-jax plot "${dirs[@]}" --out "$root.png" --title "$task: DATS and RTAC across delays (Fig. 5)"
