#!/bin/bash
# Session 32: the test split in both Recall@1% counts (descriptor order + baselines; service order).
set -u
cd /work/main
export OMP_NUM_THREADS=1
C=.venv/bin/cctnet
mkdir -p runs/v6_shipped runs/s32 results/s32 logs
cp model/weights/cctnet.pt runs/v6_shipped/cctnet.pt
echo "start $(date -u +%T)"
( $C eval --split datasets/test --checkpoint "CCTNet v6 (shipped)=runs/v6_shipped/cctnet.pt" \
    --baselines scan_context,fast_histogram,m2dp --threads 1 --out results/s32/test_desc > logs/s32_eval.log 2>&1
  echo "eval done $(date -u +%T) rc=$?" ) &
( .venv/bin/python scripts/candidate_pool_study.py --split datasets/test --checkpoint runs/v6_shipped/cctnet.pt \
    --configs 75/25/2 --weights "" --save runs/s32/test.npz --save-only > logs/s32_pool.log 2>&1
  echo "pool done $(date -u +%T) rc=$?"
  .venv/bin/python -m scripts.bev_nearest_study --split datasets/test --pools runs/s32/test.npz \
    --tolerances 8/20 --out results/s32/test_service.json > logs/s32_bev.log 2>&1
  echo "bev done $(date -u +%T) rc=$?" ) &
wait
echo "all done $(date -u +%T)"
