#!/bin/bash
# The MRSA candidates' paired validation table (seeds 30000-30024, K = 3): each against GameAD as trained (per-mode
# normalisation, beta 2), GameAD without MRSA and the baseline. usage: mrsa_pairs.sh CANDIDATE... (run from /work/main)
cd /work/main
G='runs/probe_k/gamead/closed_loop/episodes_gamead-seed0__k3_*_pid.jsonl'
B='runs/probe_k/baseline/closed_loop/episodes_baseline-seed0__k3_*_pid.jsonl'
N='runs/probe_k/val/episodes_no_mrsa-seed0__k3_*_pid.jsonl'
args=()
for c in "$@"; do
  C="runs/probe_k/val/episodes_${c}-seed0__k3_*_pid.jsonl"
  args+=(--pair "$c − GameAD" "$G" "$C" --pair "$c − without MRSA" "$N" "$C" --pair "$c − baseline" "$B" "$C")
done
exec .venv/bin/python bench/paired_episodes.py "${args[@]}" --out results/study_crowd/mrsa_validation
