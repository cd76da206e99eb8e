#!/usr/bin/env bash
# Regenerates the shipped model repository assets/models/default/ (and, with --single-source,
# the single-source perception models of the paper experiments in assets/models/sources/).
#
#   scripts/train-default-models.sh [--data DIR] [--single-source] [--only perception|dynamics|sources]
#
# --only sources trains just the single-source models (implies --single-source).
#
# Every dataset is collected from a fixed seed, so the data are identical on every machine;
# training is seeded too (burn flex on the CPU; results can differ in the last bits between
# machines because of threading). Takes about 65 minutes on a 2-core machine for the defaults
# (perception 37 + 17 min, dynamics 9 x 13 s plus collection).
set -euo pipefail
cd "$(dirname "$0")/.."

data=target/default-model-data
single=0
only=all
while [ $# -gt 0 ]; do
  case "$1" in
    --data) data="$2"; shift 2 ;;
    --single-source) single=1; shift ;;
    --only) only="$2"; shift 2 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done

cargo build --release -p hint-sim -p hint-models
sim=target/release/hint-sim
train=target/release/hint-train
out=assets/models/default

collect() { # robot env steps seed policy dir
  [ -f "$6/manifest.json" ] || "$sim" collect --robot "$1" --env "$2" --steps "$3" --seed "$4" --policy "$5" --out "$6" --force
}

# Perception data: the paper's four heterogeneous sources, 30k steps each.
collect car room 30000 1 correlated "$data/perc-car-room"
collect kobuki office 30000 2 correlated "$data/perc-kobuki-office"
collect jackal urban 30000 3 correlated "$data/perc-jackal-urban"
collect person industrial 30000 4 correlated "$data/perc-person-industrial"

if [ "$only" = sources ]; then single=1; fi

if [ "$only" = all ] || [ "$only" = perception ]; then
  perc=("$data/perc-car-room" "$data/perc-kobuki-office" "$data/perc-jackal-urban" "$data/perc-person-industrial")
  # Stage 1: 40k steps with equal source ratios. Stage 2: 24k more from stage 1's weights with
  # car/room sampled twice as often, since it was the one source still under AUC 0.90.
  "$train" perception --force --out "$data/perception-stage1" --name perception-shared \
    --data "${perc[@]}" --steps 40000 --val-every 2000 --seed 1
  "$train" perception --force --out "$out/perception" --name perception-shared \
    --init "$data/perception-stage1" --data "${perc[@]}" --env-ratio 2 1 1 1 \
    --steps 24000 --val-every 2000 --seed 2
fi

if [ "$only" = all ] || [ "$only" = dynamics ]; then
  # Dynamics data: per robot, a uniform and a correlated random walk in the open urban world.
  seed=100
  for robot in car car-limited car-right-only car-lag jackal jackal-limited kobuki drone-slow drone-fast; do
    seed=$((seed + 1))
    collect "$robot" urban 20000 "$seed" uniform "$data/dyn-$robot-uniform"
    collect "$robot" urban 20000 "$((seed + 50))" correlated "$data/dyn-$robot-correlated"
    "$train" dynamics --force --out "$out/dynamics/$robot" \
      --data "$data/dyn-$robot-uniform" "$data/dyn-$robot-correlated" --steps 20000 --seed 1
  done
fi

if [ "$single" = 1 ]; then
  src=assets/models/sources
  # 8,000 steps each (about 9 minutes on 2 cores): the single-source jackal model trained for
  # 20,000 peaked near 10,000 and then overfit; every mix gets the same recipe.
  p() { local name=$1; shift; "$train" perception --force --out "$src/$name" --name "perception-$name" --data "$@" --steps 8000 --val-every 2000 --seed 1; }
  p jackal "$data/perc-jackal-urban"
  p kobuki "$data/perc-kobuki-office"
  p person "$data/perc-person-industrial"
  p kobuki+jackal "$data/perc-kobuki-office" "$data/perc-jackal-urban"
  p kobuki+jackal+person "$data/perc-kobuki-office" "$data/perc-jackal-urban" "$data/perc-person-industrial"
fi
