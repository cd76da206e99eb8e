#!/usr/bin/env bash
# The paper's data-source experiment at the served recipe's scale: regenerates the five
# perception models of assets/models/sources/ (kobuki, jackal, person, kobuki+jackal,
# kobuki+jackal+person) that `hint-bench paper --tables data-sources` deploys on the Jackal.
#
#   scripts/train-source-models.sh [--data DIR] [--out DIR] [--ship DIR] [--only NAME]
#                                  [--pose-units deployed|own]
#
# Each source drives only in its own environment, as in the paper: kobuki in offices, jackal in
# the city, person (a hand-held camera) in warehouses, over 100 training worlds each (the same
# many-world random walks the shipped model's recipe collects, scripts/train-default-models.sh).
# Every model has the served architecture (BADGR's network with spatial attention) and the
# served training length and schedule: 16,000 steps at lr 3e-4, then 12,000 at 1.5e-4, batch 32,
# time stretch 3 on half the windows, collision rebalancing 50:50, the same seeds. Mixes sample
# their sources equally (the paper's environment rebalancing, 50:50 and 33:33:33). So the five
# differ in their data alone.
#
# Pose units (--pose-units, default deployed): every model measures its pose-change inputs in the
# units of the robot the table deploys, the Jackal (`hint-train --pose-scale-from` the Jackal's
# data), whatever data it trains on. A model is conditioned on the pose changes of the robot
# that uses it, so a mix should not rescale them by its other sources' stride (the person's long
# steps widened the three-source mix's forward unit from 0.54 to 0.85 m). Decided on dev worlds,
# docs/RESULTS.md section 11; on test worlds the mixes' gain stayed inside its interval (section
# 1). `own` is the earlier recipe: the spread of the model's own data.
#
# Resumable: a stage whose model directory is complete (manifest.json) is skipped, so an
# interrupted run loses at most the stage it was in. Measured on 2 cores: stage 1 of the jackal
# model 51 min (16,000 steps at 167 windows/s), stage 2 74 min on a shared machine: about two
# hours per model, ten for all five, plus ~10 minutes of collection.
#
# The models and their first stages are trained into assets/models/sources-training/ (--out),
# which is tracked: a session that is cut off commits the stages it finished and the next one
# resumes from them (the data is regenerated, deterministically, in ~10 minutes). They are copied
# into assets/models/sources/ (--ship) only when all five are complete, so the shipped table
# never mixes two recipes.
set -euo pipefail
cd "$(dirname "$0")/.."

data=target/source-model-data
out=assets/models/sources-training
ship=assets/models/sources
only=""
pose_units=deployed
while [ $# -gt 0 ]; do
  case "$1" in
    --data) data="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --ship) ship="$2"; shift 2 ;;
    --only) only="$2"; shift 2 ;;
    --pose-units) pose_units="$2"; shift 2 ;;
    -h|--help) sed -n 2,35p "$0"; exit 0 ;;
    *) echo "unknown argument $1" >&2; exit 2 ;;
  esac
done

case "$pose_units" in
  deployed|own) ;;
  *) echo "--pose-units takes deployed or own, not '$pose_units'" >&2; exit 2 ;;
esac

# HINT_BIN: a folder holding hint-sim and hint-train already built (a long run in the background
# keeps its own copy, so that rebuilding the workspace meanwhile does not change them).
if [ -n "${HINT_BIN:-}" ]; then
  sim=$HINT_BIN/hint-sim
  train=$HINT_BIN/hint-train
else
  cargo build --release -p hint-sim -p hint-models
  bin=${CARGO_TARGET_DIR:-target}/release
  sim=$bin/hint-sim
  train=$bin/hint-train
fi
mkdir -p "$data" "$out"

# The stages in --out are resumed only under the recipe that trained them.
recipe="pose-units $pose_units"
if [ -f "$out/RECIPE" ] && [ "$(cat "$out/RECIPE")" != "$recipe" ]; then
  echo "$out was trained with '$(cat "$out/RECIPE")', not '$recipe': pass another --out, or" \
    "the --pose-units it was trained with" >&2
  exit 2
fi
echo "$recipe" > "$out/RECIPE"

collect() { # robot env steps seed worlds dir
  [ -f "$6/manifest.json" ] || "$sim" collect --robot "$1" --env "$2" --steps "$3" --seed "$4" \
    --worlds "$5" --out "$6" --force
}

# The shipped recipe's many-world walks of these three sources (same seeds, so the same data).
collect kobuki office 60000 20000 100 "$data/mw-kobuki-office"
collect jackal urban 80000 30000 100 "$data/mw-jackal-urban"
collect person industrial 60000 40000 100 "$data/mw-person-industrial"

model() { # name dataset...
  local name=$1; shift
  [ -z "$only" ] || [ "$only" = "$name" ] || return 0
  local stage1="$out/$name-stage1" units=()
  [ "$pose_units" = own ] || units=(--pose-scale-from "$data/mw-jackal-urban")
  if [ ! -f "$stage1/manifest.json" ]; then
    "$train" perception --force --out "$stage1" --name "perception-$name" --attention \
      --data "$@" "${units[@]}" --steps 16000 --lr 3e-4 --val-every 4000 --seed 5 \
      --time-stretch 3 --stretch-fraction 0.5
  fi
  if [ ! -f "$out/$name/manifest.json" ] || [ "$out/$name/manifest.json" -ot "$stage1/manifest.json" ]; then
    "$train" perception --force --out "$out/$name" --name "perception-$name" --model-version 2 \
      --attention --init "$stage1" --data "$@" --steps 12000 --lr 1.5e-4 --val-every 4000 \
      --seed 6 --time-stretch 3 --stretch-fraction 0.5
    cp "$stage1/manifest.json" "$out/$name/stage1-manifest.json"
  fi
}

model jackal "$data/mw-jackal-urban"
model kobuki+jackal "$data/mw-kobuki-office" "$data/mw-jackal-urban"
model person "$data/mw-person-industrial"
model kobuki+jackal+person "$data/mw-kobuki-office" "$data/mw-jackal-urban" "$data/mw-person-industrial"
model kobuki "$data/mw-kobuki-office"

# Ship the set only when it is whole (and not for --only).
names=(kobuki jackal person kobuki+jackal kobuki+jackal+person)
for n in "${names[@]}"; do
  [ -f "$out/$n/manifest.json" ] || { echo "not shipped: $out/$n is not trained yet" >&2; exit 0; }
done
if [ -z "$only" ]; then
  "$train" seal --model "${names[@]/#/$out/}"
  for n in "${names[@]}"; do
    rm -rf "${ship:?}/$n" && cp -r "$out/$n" "$ship/$n"
  done
  echo "shipped the five source models to $ship" >&2
fi
