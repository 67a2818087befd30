#!/bin/bash
# Session 33: the service order on the test split again, with the faster second stage (commit 56e21e8):
# every figure is expected equal to session 32's up to ties that the old code broke by float rounding.
set -u
cd /work/main
export OMP_NUM_THREADS=1
mkdir -p runs/v6_shipped runs/s33 results/s33 logs
cp model/weights/cctnet.pt runs/v6_shipped/cctnet.pt
echo "start $(date -u +%T)"
.venv/bin/python scripts/candidate_pool_study.py --split datasets/test --checkpoint runs/v6_shipped/cctnet.pt \
    --configs 75/25/2 --weights "" --save runs/s33/test.npz --save-only > logs/s33_pool.log 2>&1
echo "pool done $(date -u +%T) rc=$?"
.venv/bin/python -m scripts.bev_nearest_study --split datasets/test --pools runs/s33/test.npz \
    --tolerances 8/20 --out results/s33/test_service.json > logs/s33_bev.log 2>&1
echo "bev done $(date -u +%T) rc=$?"
