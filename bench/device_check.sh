#!/usr/bin/env bash
# The GPU check of issue 14, one prepared script: on a CUDA machine it runs
#   1. bench/model_latency.py, tiny-camera and paper-camera, GameAD and baseline, batch 1, bf16, channels_last,
#      eager and then torch.compile;
#   2. bench/deformable_speed.py, forward and forward + backward, Q = 900, batch 1 and 2;
#   3. bench/device_report.py train-loop, 50 paper-camera training steps on random frames (steps/s, peak memory), and
#      50 of small-camera (issue 30's CPU recipe: dense depth, 2D head, seeded queries) at batch 2;
# and writes results/gpu.md (atomically) from what the parts wrote. Each part has its own timeout; together they stay
# under 8.5 minutes (a part that times out is named in the report, the rest still run). Commit results/gpu.md after.
#
# Without CUDA it prints "no CUDA device: skipping <part>" for each part, runs a seconds-long CPU smoke of each
# instead ("cpu smoke <part>: ok"), leaves results/gpu.md alone, writes the dry run's report to
# results/gpu_dry_run.md (or $DEVICE_CHECK_DRY_OUT) and exits 0.
#
#   bash bench/device_check.sh                        # on the GPU machine: python3 there holds CUDA torch
#   PYTHON=.venv/bin/python bash bench/device_check.sh   # the CPU dry run here
# Environment: PYTHON (interpreter; default .venv/bin/python if present, else python3), DEVICE_CHECK_TINY=1 (the
# tests: the dry run's report stays in its temporary folder), DEVICE_CHECK_DRY_OUT (where the dry run's report goes).
set -u
cd "$(dirname "$0")/.."
ROOT=$(pwd)
if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
PARTS=$(mktemp -d)
trap 'rm -rf "$PARTS"' EXIT
STATUS="$PARTS/status.txt"
: >"$STATUS"

CUDA=$("$PYTHON" -c "import torch; print(int(torch.cuda.is_available()))" 2>/dev/null || echo 0)
"$PYTHON" - "$PARTS/env.json" "$CUDA" <<'EOF'
import datetime, json, subprocess, sys, torch
cuda = sys.argv[2] == "1"
def git(*args):
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"
env = {"device": torch.cuda.get_device_name(0) if cuda else "cpu (no CUDA device)", "torch": torch.__version__,
       "cuda": torch.version.cuda or "none", "commit": git("rev-parse", "--short", "HEAD"),
       "dirty": bool(git("status", "--porcelain", "--untracked-files=no").strip("?")),
       "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
json.dump(env, open(sys.argv[1], "w"))
print(f"device check: {env['device']}, torch {env['torch']}, commit {env['commit']}")
EOF

# part NAME LIMIT_S CMD...: run one part under its timeout, log to the parts folder, record its exit status
part() {
    local name=$1 limit=$2
    shift 2
    local start=$SECONDS
    timeout --kill-after=10 "$limit" "$@" >"$PARTS/$name.log" 2>&1
    local rc=$?
    echo "$name $rc" >>"$STATUS"
    if [ "$rc" -eq 0 ]; then
        echo "$name: ok ($((SECONDS - start)) s)"
    else
        echo "$name: FAILED with exit $rc after $((SECONDS - start)) s (124 = timed out at ${limit} s); log tail:"
        tail -n 20 "$PARTS/$name.log"
    fi
    return "$rc"
}

PY=("$PYTHON")
if [ "$CUDA" = "1" ]; then
    part model_latency 90 "${PY[@]}" bench/model_latency.py --device cuda --repeats 20 --warmup 3 \
        --json "$PARTS/model_latency_1_eager.json"
    part model_latency_compile 130 "${PY[@]}" bench/model_latency.py --device cuda --repeats 20 --warmup 3 --compile \
        --json "$PARTS/model_latency_2_compile.json"
    part deformable_forward 55 "${PY[@]}" bench/deformable_speed.py --device cuda --batch-sizes 1 2 --queries 900 \
        --repeats 10 --warmup 3 --out "$PARTS/deformable_1_forward.json"
    part deformable_backward 55 "${PY[@]}" bench/deformable_speed.py --device cuda --batch-sizes 1 2 --queries 900 \
        --repeats 10 --warmup 3 --backward --out "$PARTS/deformable_2_backward.json"
    part train_loop 110 "${PY[@]}" bench/device_report.py train-loop --preset paper-camera --steps 50 --warmup 5 \
        --device cuda --json "$PARTS/train_paper.json"
    part train_small 45 "${PY[@]}" bench/device_report.py train-loop --preset small-camera --steps 50 --warmup 5 \
        --batch 2 --device cuda --json "$PARTS/train_small.json"
    "$PYTHON" - "$STATUS" "$PARTS/status.json" <<'EOF'
import json, sys
status = dict(line.split() for line in open(sys.argv[1]) if line.strip())
json.dump({k: int(v) for k, v in status.items()}, open(sys.argv[2], "w"))
EOF
    "$PYTHON" bench/device_report.py report --parts "$PARTS" --out results/gpu.md && cat results/gpu.md
    echo "device check done in $SECONDS s: commit results/gpu.md"
    exit 0
fi

# --- no CUDA: the dry run -----------------------------------------------------------------------------------------
for name in model_latency deformable_speed train_loop; do
    echo "no CUDA device: skipping $name (its CUDA run); a CPU smoke of it instead"
done
smoke() {
    local name=$1
    shift
    if part "smoke_$name" 120 "$@"; then echo "cpu smoke $name: ok"; else echo "cpu smoke $name: FAILED"; fi
}
smoke model_latency "${PY[@]}" bench/model_latency.py --smoke --repeats 1 --threads 1 \
    --json "$PARTS/model_latency_smoke.json"
smoke deformable_speed "${PY[@]}" bench/deformable_speed.py --batch-sizes 1 --queries 16 --channels 16 --groups 2 \
    --height 32 --width 64 --repeats 1 --warmup 0 --backward --memory-paths inplace \
    --out "$PARTS/deformable_smoke.json"
smoke train_loop "${PY[@]}" bench/device_report.py train-loop --preset paper-camera --smoke --steps 3 --warmup 1 \
    --device cpu --json "$PARTS/train_smoke.json"
smoke train_small "${PY[@]}" bench/device_report.py train-loop --preset small-camera --smoke --steps 3 --warmup 1 \
    --batch 2 --device cpu --json "$PARTS/train_small_smoke.json"
"$PYTHON" - "$STATUS" "$PARTS/status.json" <<'EOF'
import json, sys
status = dict(line.split() for line in open(sys.argv[1]) if line.strip())
json.dump({k: int(v) for k, v in status.items()}, open(sys.argv[2], "w"))
EOF
DRY_OUT=${DEVICE_CHECK_DRY_OUT:-results/gpu_dry_run.md}
if [ "${DEVICE_CHECK_TINY:-0}" = "1" ]; then DRY_OUT=$PARTS/gpu_dry_run.md; fi
"$PYTHON" bench/device_report.py report --parts "$PARTS" --out "$DRY_OUT" || exit 1
echo "dry run done in $SECONDS s: results/gpu.md untouched (the dry run's report: $DRY_OUT)"
exit 0
