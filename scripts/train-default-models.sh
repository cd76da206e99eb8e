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
# machines because of threading). Takes about two and a half hours on a 2-core machine for the
# defaults (perception stages 37 + 17 + 2 x ~8-14 min + 26 min, an on-policy round ~13 min, the
# 20-step model 14 min, dynamics
# 9 x 13 s plus collection).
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
  # Stages 1-2 (the first shipped model): 40k steps with equal source ratios, then 24k more with
  # car/room sampled twice as often. One world per source.
  "$train" perception --force --out "$data/perception-stage1" --name perception-shared \
    --data "${perc[@]}" --steps 40000 --val-every 2000 --seed 1
  "$train" perception --force --out "$data/perception-stage2" --name perception-shared \
    --init "$data/perception-stage1" --data "${perc[@]}" --env-ratio 2 1 1 1 \
    --steps 24000 --val-every 2000 --seed 2

  # Many worlds: the same four sources over hundreds of training worlds (hint_sim::split:
  # seeds below 1,000,000), car/room at 300k steps.
  "$sim" collect --robot car --env room --steps 300000 --seed 10000 --worlds 300 --out "$data/mw-car-room" --force
  "$sim" collect --robot kobuki --env office --steps 60000 --seed 20000 --worlds 100 --out "$data/mw-kobuki-office" --force
  "$sim" collect --robot jackal --env urban --steps 80000 --seed 30000 --worlds 100 --out "$data/mw-jackal-urban" --force
  "$sim" collect --robot person --env industrial --steps 60000 --seed 40000 --worlds 100 --out "$data/mw-person-industrial" --force

  # On-policy rounds: the fleet drives to goals through a server (default rewards) with
  # exploration noise (0.3 of half the action range) in training worlds, and logs what it
  # experienced (hint-robot --record); the labels are the robots' own collisions.
  cargo build --release -p hint-server -p hint-robot
  fleet=car:room,car-right-only:room,car-lag:room,car-limited:room,jackal:urban,jackal-limited:urban,kobuki:office
  on_policy() { # perception-model first-world worlds out
    local repo="$data/repo-$(basename "$1")"
    rm -rf "$repo" && mkdir -p "$repo"
    ln -s "$(realpath "$1")" "$repo/perception"
    ln -s "$(realpath "$out/dynamics")" "$repo/dynamics"
    # Plaintext on loopback, for this script's own robots only.
    target/release/hint-server --device cpu --models "$repo" --listen 127.0.0.1:50061 --insecure &
    local server=$!
    sleep 3
    target/release/hint-robot --server http://127.0.0.1:50061 --fleet "$fleet" --world-seed "$2" \
      --worlds "$3" --episodes 3 --samples 1024 --record "$data/$4" --explore 0.3 --timeout-ms 30000
    kill $server; wait $server 2>/dev/null || true
  }
  # Round 1 with the stage-2 model, 200 worlds per robot. (The shipped model's round ran before
  # the server's tuned default weights existed, with the presets' collision weight 1.)
  on_policy "$data/perception-stage2" 60000 40 op1
  on_policy "$data/perception-stage2" 60040 160 op1b

  # Random walks in many worlds (car 2 : kobuki 1 : jackal 1 : person 1) plus the on-policy logs
  # (car variants 2, jackal and kobuki 1 in all, per round).
  mw=("$data/mw-car-room" "$data/mw-kobuki-office" "$data/mw-jackal-urban" "$data/mw-person-industrial")
  ratios=(2 1 1 1)
  add_round() {
    for d in car-room car-right-only-room car-lag-room car-limited-room; do mw+=("$data/$1/$d"); ratios+=(0.25); done
    for d in jackal-urban jackal-limited-urban kobuki-office; do mw+=("$data/$1/$d"); ratios+=(0.1667); done
  }
  add_round op1; add_round op1b
  # Stage 3: from stage 2's weights, two segments of 8,000 steps.
  # (A second on-policy round with this model and 8,000 more steps on everything scored lower
  # on dev worlds, so it is not part of the recipe; docs/RESULTS.md.)
  prev="$data/perception-stage2"
  for seg in 1 2; do
    dest="$data/perception-stage3-$seg"
    "$train" perception --force --out "$dest" --name perception-shared \
      --init "$prev" --data "${mw[@]}" --env-ratio "${ratios[@]}" --steps 8000 --val-every 4000 \
      --seed $((10 + seg))
    prev="$dest"
  done
  # Stage 4 (shipped): 8,000 steps more on the same data with time-stretch augmentation: half
  # the windows' paths resampled at 2x or 3x (the same path driven faster, with the collisions
  # the robot had on it), so collisions farther along the horizon are learned. Chosen on dev
  # worlds (+2.5 points mean over 800 paired episodes; a further 4x segment did not help).
  "$train" perception --force --out "$out/perception" --name perception-shared --model-version 2 \
    --init "$prev" --data "${mw[@]}" --env-ratio "${ratios[@]}" --steps 8000 --val-every 4000 \
    --seed 21 --time-stretch 3 --stretch-fraction 0.5
  # The long perception model (perception-long/, ~14 min): the shipped model continued over a
  # 20-step horizon on the same data, to judge the robots the service plans two horizons ahead
  # (hint_engine::defaults::LONG_HORIZON_ROBOTS, the limited Jackal; chosen on dev worlds).
  "$train" perception --force --out "$out/perception-long" --name perception-shared-h20 \
    --init "$out/perception" --horizon 20 --data "${mw[@]}" --env-ratio 2 1 1 1 --steps 6000 \
    --val-every 3000 --seed 41 --time-stretch 3 --stretch-fraction 0.5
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
