#!/usr/bin/env bash
# Regenerates the shipped model repository assets/models/default/ (and, with --single-source,
# the five data-source models of the first, small-scale recipe, one world and 8,000 steps each,
# into target/small-source-models/: their kobuki is assets/models/weak/kobuki, the flywheel's
# weak start. The shipped data-source models, assets/models/sources/, are
# scripts/train-source-models.sh's).
#
#   scripts/train-default-models.sh [--data DIR] [--single-source] [--only perception|dynamics|sources]
#
# --only sources trains just the small-scale data-source models (implies --single-source).
#
# Every dataset is collected from a fixed seed, so the data are identical on every machine;
# training is seeded too (burn flex on the CPU; results can differ in the last bits between
# machines because of threading). Takes about two and a half hours on a 2-core machine for the
# defaults (perception 18 + 12 min, the 20-step model ~14 min, three on-policy rounds of ~5-12 min,
# two fine-tunes of 5-7 min, the version 4 student ~17 min and version 5 ~27 min, dynamics
# 9 x 13 s, plus collection).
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
bin=${CARGO_TARGET_DIR:-target}/release
sim=$bin/hint-sim
train=$bin/hint-train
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

# Dynamics first: the perception recipe's on-policy rounds drive the robots with them.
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

if [ "$only" = all ] || [ "$only" = perception ]; then
  # Many worlds: the same four sources over hundreds of training worlds (hint_sim::split:
  # seeds below 1,000,000), car/room at 300k steps.
  "$sim" collect --robot car --env room --steps 300000 --seed 10000 --worlds 300 --out "$data/mw-car-room" --force
  "$sim" collect --robot kobuki --env office --steps 60000 --seed 20000 --worlds 100 --out "$data/mw-kobuki-office" --force
  "$sim" collect --robot jackal --env urban --steps 80000 --seed 30000 --worlds 100 --out "$data/mw-jackal-urban" --force
  "$sim" collect --robot person --env industrial --steps 60000 --seed 40000 --worlds 100 --out "$data/mw-person-industrial" --force

  # Version 2 (BADGR's head, shipped until 2026-12-19) was trained in four stages from one world
  # per source, then these many worlds plus two on-policy rounds of the fleet driving through a
  # server; its recipe is this script as of commit 5eee09b, its numbers in docs/RESULTS.md.
  # Version 3 (shipped): spatial attention in the head (hint_models::perception), trained from
  # scratch on the four many-world random walks (no earlier model): 16,000 steps at lr 3e-4
  # (~18 min), then 12,000 at 1.5e-4 (~12 min), with time stretch: half the windows' paths
  # resampled at 2x or 3x (the same path driven faster, with its collisions); chosen on dev
  # worlds over version 2 (docs/RESULTS.md, section 2). Then two on-policy rounds (stages 3
  # and 4, below).
  mw4=("$data/mw-car-room" "$data/mw-kobuki-office" "$data/mw-jackal-urban" "$data/mw-person-industrial")
  "$train" perception --force --out "$data/perception-v3-stage1" --name perception-shared \
    --attention --data "${mw4[@]}" --env-ratio 2 1 1 1 --steps 16000 --lr 3e-4 --val-every 2000 \
    --seed 5 --time-stretch 3 --stretch-fraction 0.5
  "$train" perception --force --out "$data/perception-v3-stage2" --name perception-shared --model-version 3 \
    --attention --init "$data/perception-v3-stage1" --data "${mw4[@]}" --env-ratio 2 1 1 1 \
    --steps 12000 --lr 1.5e-4 --val-every 2000 --seed 6 --time-stretch 3 --stretch-fraction 0.5
  # The long perception model (perception-long/, ~14 min): stage 2 continued over a
  # 20-step horizon on the same data, to judge the robots the service plans two horizons ahead
  # (those whose serving profile says [horizon] blocks = 2: the limited Jackal; chosen on dev worlds).
  "$train" perception --force --out "$out/perception-long" --name perception-shared-h20 \
    --attention --init "$data/perception-v3-stage2" --horizon 20 --data "${mw4[@]}" --env-ratio 2 1 1 1 --steps 6000 \
    --val-every 3000 --seed 41 --time-stretch 3 --stretch-fraction 0.5
  # Stages 3 and 4 (stage 4 shipped since 2026-12-20): two on-policy rounds. Each time the fleet
  # drives to goals through a server holding the model so far (default rewards and views, 1,024
  # samples, exploration noise 0.3 of half the action range) in 60 new training worlds (3 starts
  # each, ~12 min) and logs what it experienced (hint-robot --record; the labels are the robots'
  # own collisions, ~40,000 steps a round); the model is then fine-tuned 6,000 steps on the
  # random walks plus every round's logs so far (~5-7 min). Chosen on dev worlds
  # (docs/RESULTS.md, section 2). The servers ran in bf16 (a CPU with avx512_bf16); elsewhere
  # set HINT_PRECISION=fp32, and the logs differ in detail.
  cargo build --release -p hint-server -p hint-robot
  fleet=car:room,car-right-only:room,car-lag:room,car-limited:room,jackal:urban,jackal-limited:urban,kobuki:office
  on_policy() { # perception-model first-world out
    local repo="$data/repo-$(basename "$1")"
    rm -rf "$repo" && mkdir -p "$repo"
    ln -s "$(realpath "$1")" "$repo/perception"
    ln -s "$(realpath "$out/dynamics")" "$repo/dynamics"
    ln -s "$(realpath "$out/perception-long")" "$repo/perception-long"
    # Plaintext on loopback, for this script's own robots only.
    "$bin"/hint-server --device cpu --precision "${HINT_PRECISION:-bf16}" --models "$repo" \
      --ensemble "${views:-tuned}" --listen 127.0.0.1:50061 --insecure &
    local server=$!
    sleep 4
    rm -rf "$data/$3"
    "$bin"/hint-robot --server http://127.0.0.1:50061 --fleet "$fleet" --world-seed "$2" \
      --worlds 60 --episodes 3 --samples 1024 --record "$data/$3" --explore 0.3 --timeout-ms 30000
    kill $server; wait $server 2>/dev/null || true
  }
  logs=()
  ratios=(2 1 1 1)
  add_round() { # the car variants' logs a quarter each, the Jackals' and the kobuki's a sixth
    for d in car-room car-right-only-room car-lag-room car-limited-room; do logs+=("$data/$1/$d"); ratios+=(0.25); done
    for d in jackal-urban jackal-limited-urban kobuki-office; do logs+=("$data/$1/$d"); ratios+=(0.1667); done
  }
  round() { # model-so-far first-world logs-name out seed
    on_policy "$1" "$2" "$3"
    add_round "$3"
    "$train" perception --force --out "$4" --name perception-shared --model-version 3 \
      --attention --init "$1" --data "${mw4[@]}" "${logs[@]}" --env-ratio "${ratios[@]}" \
      --steps 6000 --lr 1e-4 --val-every 3000 --seed "$5" --time-stretch 3 --stretch-fraction 0.5
  }
  round "$data/perception-v3-stage2" 60000 v3op1 "$data/perception-v3-stage3" 81
  round "$data/perception-v3-stage3" 60060 v3op2 "$data/perception-v3-stage4" 82
  # Version 4 (shipped 2026-12-21 to 2026-12-25, docs/decisions/031): a student distilled from stage 4
  # judged in two views (the image and its mirror, each step's probability the larger), so that
  # one view judges as they did. One more on-policy round through a server holding stage 4 in
  # those views (training worlds 60,180-60,239; the shipped round's server also zoomed the
  # lagged car's views, so its logs differ there), then 6,000 steps from stage 4's weights on the
  # random walks and that round: the student learns the teacher's probabilities on each
  # window's own path (mixed 0.8 : 0.2 with the robot's own labels) and on 3 paths borrowed from
  # other windows of the batch (~17 min on 2 cores).
  views=mirror on_policy "$data/perception-v3-stage4" 60180 v4op1
  logs=()
  ratios=(2 1 1 1)
  add_round v4op1
  "$train" perception --force --out "$data/perception-v4" --name perception-shared --model-version 4 \
    --attention --init "$data/perception-v3-stage4" --teacher "$data/perception-v3-stage4" \
    --teacher-views mirror --distill-paths 3 --distill-weight 0.8 --data "${mw4[@]}" "${logs[@]}" \
    --env-ratio "${ratios[@]}" --steps 6000 --lr 1e-4 --val-every 3000 --seed 91 \
    --time-stretch 3 --stretch-fraction 0.5
  # Version 5 (shipped since 2026-12-25, docs/decisions/038): the same teacher, data and
  # distillation, but the student's LSTM has 32 units instead of 64, started as the teacher's
  # narrowed to its 32 units with the largest outgoing weights (--narrow); 12,000 steps at
  # lr 1.5e-4 (~27 min on 2 cores). Half the LSTM's work per sampled path.
  "$train" perception --force --out "$out/perception" --name perception-shared --model-version 5 \
    --attention --teacher "$data/perception-v3-stage4" --teacher-views mirror --lstm-hidden 32 \
    --narrow --distill-paths 3 --distill-weight 0.8 --data "${mw4[@]}" "${logs[@]}" \
    --env-ratio "${ratios[@]}" --steps 12000 --lr 1.5e-4 --val-every 3000 --seed 93 \
    --time-stretch 3 --stretch-fraction 0.5
  for st in 1 2 3 4; do
    for f in manifest.json training.json training-curve.png; do
      cp "$data/perception-v3-stage$st/$f" "$out/perception/stage$st-$f"
    done
  done
  for f in manifest.json training.json training-curve.png; do
    cp "$data/perception-v4/$f" "$out/perception/v4-$f"
  done
fi

if [ "$single" = 1 ]; then
  src=target/small-source-models
  # 8,000 steps each (about 9 minutes on 2 cores): the single-source jackal model trained for
  # 20,000 peaked near 10,000 and then overfit; every mix gets the same recipe.
  p() { local name=$1; shift; "$train" perception --force --out "$src/$name" --name "perception-$name" --data "$@" --steps 8000 --val-every 2000 --seed 1; }
  p jackal "$data/perc-jackal-urban"
  p kobuki "$data/perc-kobuki-office"
  p person "$data/perc-person-industrial"
  p kobuki+jackal "$data/perc-kobuki-office" "$data/perc-jackal-urban"
  p kobuki+jackal+person "$data/perc-kobuki-office" "$data/perc-jackal-urban" "$data/perc-person-industrial"
fi
