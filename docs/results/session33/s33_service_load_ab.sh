#!/bin/bash
# Session 33: service throughput with today's default request (re-ranking on) on a 400-keyframe map, the
# code before (2f88502, git worktree /tmp/old) and after the faster second stage, alternating.
set -u
for round in 1 2; do
  for tree in /tmp/old /work/main; do
    name=$([ "$tree" = /tmp/old ] && echo before || echo after)
    echo "$name $round start $(date -u +%T)"
    (cd "$tree" && /work/main/.venv/bin/python -m bench.service_load --clients 4 --duration 20 \
        --keyframes 400 --out "/work/main/bench/results/service_load_s33_${name}_${round}.json" \
        > "/work/main/logs/s33_load_${name}_${round}.log" 2>&1)
    echo "$name $round done $(date -u +%T) rc=$?"
  done
done
