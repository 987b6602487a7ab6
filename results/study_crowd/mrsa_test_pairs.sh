#!/bin/bash
# The held-out test of the MRSA choice (M = 32), K = 3, test seeds 40000+ (the study's): against the baseline at
# training seeds 0 and 1 (and pooled), against GameAD as it was (M = 8), and each module removed from it (seed 0).
cd /work/main
t=runs/probe_k/test
ep() { echo "$t/episodes_$1-seed$2__k3_*_pid.jsonl"; }
exec .venv/bin/python bench/paired_episodes.py \
  --pair "GameAD (M = 32) − baseline, seed 0" "$(ep baseline 0)" "$(ep top_m_32 0)" \
  --pair "GameAD (M = 32) − baseline, seed 1" "$(ep baseline 1)" "$(ep top_m_32 1)" \
  --pair "GameAD (M = 32) − baseline, seeds 0 + 1" "$(ep baseline 0);$(ep baseline 1)" "$(ep top_m_32 0);$(ep top_m_32 1)" \
  --pair "GameAD (M = 32) − GameAD (M = 8), seed 0" "$(ep gamead 0)" "$(ep top_m_32 0)" \
  --pair "without MRSA − GameAD (M = 32), seed 0" "$(ep top_m_32 0)" "$(ep no_mrsa 0)" \
  --pair "without SPA − GameAD (M = 32), seed 0" "$(ep top_m_32 0)" "$(ep no_spa_m32 0)" \
  --pair "without RCES − GameAD (M = 32), seed 0" "$(ep top_m_32 0)" "$(ep no_rces_m32 0)" \
  --out results/study_crowd/mrsa_test
