#!/bin/bash
# Session 33: the demo drive (make demo's job) on the code before (2f88502, a git worktree in /tmp/old) and
# after the faster second stage, back to back, same venv, otherwise idle machine. Order: before, after.
set -u
mkdir -p /work/main/logs
for tree in /tmp/old /work/main; do
  name=$([ "$tree" = /tmp/old ] && echo before || echo after)
  echo "$name start $(date -u +%T)"
  (cd "$tree" && /work/main/.venv/bin/python -m service.cli demo > /work/main/logs/s33_demo_$name.log 2>&1)
  echo "$name done $(date -u +%T) rc=$?"
  cp "$tree/demo_out/demo_steps.csv" "/work/main/logs/s33_demo_steps_$name.csv"
done
