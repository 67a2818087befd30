#!/bin/bash
# Session 31, test in the descriptor order: v6 and B as soon as B ends (beside A's run), then A.
# As run: A stopped at max_minutes (step 507) and the A step below then raced its resume (both wrote
# results/s31/test_desc_A while best.pt was replaced); its output was discarded and A was scored again by hand.
cd /work/main
while pgrep -f "config configs/v18_ft_plain_d80.json" > /dev/null; do sleep 20; done
echo "B done $(date -u +%T)"
OMP_NUM_THREADS=1 .venv/bin/cctnet eval --split datasets/test --baselines none --threads 1 \
  --checkpoint "v6=runs/v6_shipped/cctnet.pt" --checkpoint "B plain=runs/v18_ft_plain_d80/best.pt" \
  --out results/s31/test_desc_v6_B > logs/eval_desc_v6_B.log 2>&1
echo "eval v6+B done $(date -u +%T) rc=$?"
while pgrep -f "config configs/v18_ft_hard_d80.json" > /dev/null; do sleep 20; done
echo "A done $(date -u +%T)"
OMP_NUM_THREADS=2 .venv/bin/cctnet eval --split datasets/test --baselines none --threads 2 \
  --checkpoint "A hard=runs/v18_ft_hard_d80/best.pt" --out results/s31/test_desc_A > logs/eval_desc_A.log 2>&1
echo "eval A done $(date -u +%T) rc=$?"
