#!/bin/bash
# Session 31 rerun of session 29's plan: data, warm-up, A and B, test scoring.
# As run: this script was stopped at 11:07 UTC while both runs trained (they went on); its test steps
# were replaced by s31_stage2.sh, and the service-order steps at its end were not run.
set -u
cd /work/main
export OMP_NUM_THREADS=1
C=.venv/bin/cctnet
mkdir -p runs/v6_shipped runs/s31 results/s31 logs
cp model/weights/cctnet.pt runs/v6_shipped/cctnet.pt
echo "sims start $(date -u +%T)"
( for s in 0 1 2; do $C sim --preset train_sparse --seed $s --out datasets/sparse_s$s > logs/sim_sparse_$s.log 2>&1; done
  $C sim --preset val_city --seed 0 --out datasets/val_city > logs/sim_val.log 2>&1 ) &
( for s in 3 4 5; do $C sim --preset train_sparse --seed $s --out datasets/sparse_s$s > logs/sim_sparse_$s.log 2>&1; done
  $C sim --preset test --seed 0 --out datasets/test > logs/sim_test.log 2>&1 ) &
wait
echo "sims done $(date -u +%T)"
$C train --config configs/v18_ft_plain_d80.json --steps 1 > logs/warm.log 2>&1
mv runs/v18_ft_plain_d80 runs/warm_onestep_v18
echo "warm done $(date -u +%T)"
$C train --config configs/v18_ft_hard_d80.json > logs/train_A.log 2>&1 &
$C train --config configs/v18_ft_plain_d80.json > logs/train_B.log 2>&1 &
wait
echo "train done $(date -u +%T)"
$C eval --split datasets/test --baselines none --threads 2 --checkpoint "v6=runs/v6_shipped/cctnet.pt" \
  --checkpoint "A hard=runs/v18_ft_hard_d80/best.pt" --checkpoint "B plain=runs/v18_ft_plain_d80/best.pt" \
  --out results/s31/test_desc > logs/eval_desc.log 2>&1
echo "eval desc done $(date -u +%T)"
OMP_NUM_THREADS=2 .venv/bin/python scripts/candidate_pool_study.py --split datasets/test \
  --checkpoint runs/v18_ft_hard_d80/best.pt --configs 75/25/2 --weights "" --save runs/s31/test_A.npz \
  --save-only > logs/pool_A.log 2>&1
OMP_NUM_THREADS=2 .venv/bin/python -m scripts.bev_nearest_study --split datasets/test --pools runs/s31/test_A.npz \
  --tolerances 8/20 --out results/s31/test_service_A.json > logs/bev_A.log 2>&1
echo "all done $(date -u +%T)"
