#!/usr/bin/env bash
# Data for configs/cctnet_generalise.json: realistic simulated worlds of two families, split so that
# validation and test see worlds training does not.
#
#   towns:        kitti_like_sparse (realistic HDL-64E, facades, crowns, bushes, parked cars), one town a seed
#   trajectories: kitti_like's sensor and scene along a real KITTI trajectory (../shared/data/trajectories),
#                 every 3rd pose (about 3 m apart, as training's frame_stride 3 on 10 Hz data)
#
#   train: towns seeds 1-6; trajectories 05 (poses 500-1600, its first loop closure), 06, 10 and 01 (a
#          highway: no revisits, but negatives and sensor views of another kind of road)
#   train_dense (not in the default list): the same roads at every pose (about 1 m apart) and six towns of
#          kitti_like at its 10 Hz rate, so that the ranking target sees neighbours 1-2 m apart
#          (docs/model.md, "Denser training frames"; its worlds are named *_k1 and town10hz_s*)
#   val:   trajectory 07 and town seed 7 (neither trajectory nor seed in train)
#   val_more (not in the default list): more validation worlds of the same two families, so that selection
#          can tell apart models a few queries apart: trajectory 07 with another scene seed (1) and town
#          seeds 8, 10 and 11 (none in train or test)
#   test:  trajectory 09, trajectory 02 (poses 3300-4661) and town seed 9 (never used for selection)
#   test_SENSOR (split "sensors", not in the default list): test worlds 02 and town seed 9 seen by
#          HDL-32E, VLP-16, OS1-64, OS1-128 and OS0-64 (`cctnet sim --sensor`), for `cctnet eval --lidar SENSOR`
#   val_OS0-64, train_OS0-64 (splits "val_sensors", "train_sensors", not in the default list): the val and
#          train worlds seen by an OS0-64 (+-45 deg), for training and selecting on a wide field of view
#          without looking at the real os0_loop (docs/model.md, "A wide field of view")
#
# Each world is written once to OUT/worlds/NAME/sequences/00 (a finished world is skipped on a rerun);
# OUT/{train,val,test}/sequences/NN are relative links to them, the layout `cctnet train` and `cctnet eval`
# read. Real scans (kitti_raw_0005) are converted and given odometry poses by `make_real` below.
# Generation can be stopped at any time: the split `link` relinks whatever worlds are finished, and a
# rerun generates only the missing ones.
#
#   scripts/make_training_data.sh [OUT=datasets/generalise] [SPLITS="val train test real"]
#   scripts/make_training_data.sh datasets/generalise link
#   scripts/make_training_data.sh datasets/generalise sensors        # or val_sensors, train_sensors
#
# Environment: PYTHON (default .venv/bin/python, else python), TRAJ (the trajectories folder), REAL (the
# real recordings folder), NICE (default 10), SENSORS (the sensors of split "sensors", default all five).
set -euo pipefail

OUT=${1:-datasets/generalise}
SPLITS=${2:-"val train test real"}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-$( [ -x "$ROOT/.venv/bin/python" ] && echo "$ROOT/.venv/bin/python" || echo python)}
TRAJ=${TRAJ:-$ROOT/../shared/data/trajectories}
REAL=${REAL:-$ROOT/../shared/data/real}
NICE=${NICE:-10}
STRIDE=3
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"

run() { nice -n "$NICE" "$PYTHON" "$@"; }

# trajectory_dir NAME FIRST LAST [K]: every K-th (default STRIDE-th) pose of kitti_NAME from line FIRST to
# LAST (1-based).
trajectory_dir() {
  local name=$1 first=$2 last=$3 k=${4:-$STRIDE}
  local dir="$OUT/trajectories/kitti_${name}_${first}_${last}_s$k"
  mkdir -p "$dir"
  for f in poses.txt times.txt; do
    awk -v a="$first" -v b="$last" -v k="$k" 'NR >= a && NR <= b && (NR - a) % k == 0' \
      "$TRAJ/kitti_$name/$f" > "$dir/$f"
  done
  cp "$TRAJ/kitti_$name/calib.txt" "$dir/calib.txt"
  echo "$dir"
}

# world NAME ARGS...: one `cctnet sim` world, skipped when it is complete (poses.txt written last).
world() {
  local name=$1; shift
  local dir="$OUT/worlds/$name"
  if [ -f "$dir/sequences/00/poses.txt" ]; then echo "world $name: done"; return; fi
  rm -rf "$dir"
  local t0=$SECONDS
  run -m service.cli sim --out "$dir" "$@"
  echo "world $name: $((SECONDS - t0)) s"
}

town() { world "town_s$1" --preset kitti_like_sparse --seed "$1"; }
along_seen_by() {  # along_seen_by SENSOR NAME FIRST LAST SEED: the world of `along` through another sensor
  world "traj${2}_${3}_${4}_s${5}_$1" --preset kitti_like --seed "$5" --sensor "$1" \
    --trajectory "$(trajectory_dir "$2" "$3" "$4")"
}
town_seen_by() {  # town_seen_by SENSOR SEED: the town of `town` through another sensor
  world "town_s$2_$1" --preset kitti_like_sparse --seed "$2" --sensor "$1"
}
SENSORS=${SENSORS:-"HDL-32E VLP-16 OS1-64 OS1-128 OS0-64"}
WIDE_SENSORS="OS0-64"  # fields of view beyond the model's rows: val and train worlds of their own
along() {  # along NAME FIRST LAST SEED [K]: every STRIDE-th pose, or every K-th (the world named *_kK)
  world "traj${1}_${2}_${3}_s$4${5:+_k$5}" --preset kitti_like --seed "$4" \
    --trajectory "$(trajectory_dir "$1" "$2" "$3" "${5:-}")"
}

# link SPLIT WORLD...: OUT/SPLIT/sequences/NN -> ../../worlds/WORLD/sequences/00 for the finished worlds.
link() {
  local split=$1; shift
  rm -rf "${OUT:?}/$split"; mkdir -p "$OUT/$split/sequences"
  local n=0
  for w in "$@"; do
    if [ -f "$OUT/worlds/$w/sequences/00/poses.txt" ]; then
      ln -s "../../worlds/$w/sequences/00" "$OUT/$split/sequences/$(printf %02d $n)"
      n=$((n + 1))
    fi
  done
  echo "$split: $n of $# worlds linked"
}
link_seen_by() {  # link_seen_by SENSOR SPLIT WORLD...: link SPLIT_SENSOR to the worlds WORLD_SENSOR
  local sensor=$1 split=$2; shift 2
  link "${split}_$sensor" $(for w in "$@"; do echo "${w}_$sensor"; done)
}

make_real() {  # kitti_raw_0005 in KITTI layout with KISS-ICP odometry (pip install -e '.[odometry]')
  local dir="$OUT/real/kitti_raw_0005/sequences/00"
  [ -f "$dir/poses.txt" ] && { echo "real kitti_raw_0005: done"; return; }
  run "$REAL/to_kitti.py" kitti_raw_0005 "$dir"
  run -m scripts.real_odometry "$dir"
}

VAL_WORLDS="traj07_1_1101_s0 town_s7"
VAL_MORE_WORLDS="traj07_1_1101_s1 town_s8 town_s10 town_s11"
TRAIN_WORLDS="town_s1 traj06_1_1101_s0 town_s2 traj05_500_1600_s0 town_s3 town_s4 traj10_1_1201_s0 town_s5
              traj01_1_1101_s0 town_s6"
DENSE_WORLDS="town10hz_s1 traj06_1_1101_s0_k1 town10hz_s2 traj05_500_1600_s0_k1 town10hz_s3 town10hz_s4
              traj10_1_1201_s0_k1 town10hz_s5 traj01_1_1101_s0_k1 town10hz_s6"
TEST_WORLDS="traj09_1_1591_s0 traj02_3300_4661_s0 town_s9"

for split in $SPLITS; do
  case $split in
    val)   along 07 1 1101 0; town 7; link val $VAL_WORLDS ;;
    val_more) along 07 1 1101 1; town 8; town 10; town 11; link val_more $VAL_MORE_WORLDS ;;
    train) town 1; along 06 1 1101 0; town 2; along 05 500 1600 0; town 3; town 4
           along 10 1 1201 0; town 5; along 01 1 1101 0; town 6
           link train $TRAIN_WORLDS ;;
    train_dense)
           along 06 1 1101 0 1; along 05 500 1600 0 1; along 10 1 1201 0 1; along 01 1 1101 0 1
           for s in 1 2 3 4 5 6; do world "town10hz_s$s" --preset kitti_like --seed "$s"; done
           link train_dense $DENSE_WORLDS ;;
    test)  along 09 1 1591 0; along 02 3300 4661 0; town 9; link test $TEST_WORLDS ;;
    sensors) for sensor in $SENSORS; do
             along_seen_by "$sensor" 02 3300 4661 0
             town_seen_by "$sensor" 9
             link "test_$sensor" "traj02_3300_4661_s0_$sensor" "town_s9_$sensor"
           done ;;
    val_sensors) for sensor in $WIDE_SENSORS; do
             along_seen_by "$sensor" 07 1 1101 0
             town_seen_by "$sensor" 7
             link_seen_by "$sensor" val $VAL_WORLDS
           done ;;
    train_sensors) for sensor in $WIDE_SENSORS; do
             for s in 1 2 3 4 5 6; do town_seen_by "$sensor" "$s"; done
             along_seen_by "$sensor" 06 1 1101 0; along_seen_by "$sensor" 05 500 1600 0
             along_seen_by "$sensor" 10 1 1201 0; along_seen_by "$sensor" 01 1 1101 0
             link_seen_by "$sensor" train $TRAIN_WORLDS
           done ;;
    real)  make_real ;;
    link)  link val $VAL_WORLDS; link val_more $VAL_MORE_WORLDS; link train $TRAIN_WORLDS; link test $TEST_WORLDS
           link train_dense $DENSE_WORLDS
           for sensor in $WIDE_SENSORS; do
             link_seen_by "$sensor" val $VAL_WORLDS; link_seen_by "$sensor" train $TRAIN_WORLDS
           done ;;
    *) echo "unknown split $split (val, val_more, train, train_dense, test, real, sensors, val_sensors, train_sensors, link)" >&2; exit 2 ;;
  esac
done
