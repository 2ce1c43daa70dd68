#!/usr/bin/env bash
# The prepared GPU check of issue #13: one script, at most ~8 minutes on one GPU machine.
#
#   bash benchmarks/device_check.sh OUT_DIR
#
# 1. the tests marked `cuda` (the CPU tests parametrised by device), in the background of
# 2. a training smoke of every recipe on CUDA with bfloat16 autocast (quick preset, 500 steps,
#    at most SMOKE_SECONDS each, all recipes at once: data collection runs on the CPU cores);
# 3. then, alone on the machine, the three planners at the papers' settings on the GPU and on
#    the CPU in the same run, for 1, 16, 64 and 256 envs (benchmarks/bench_planners_device.py).
#
# It writes OUT_DIR/device_check.md (the tables) and the logs next to it. On a machine without
# CUDA it says so, writes that into the table file, and exits 0. A dry run of the plumbing on a
# CPU machine: DEVICE=cpu AUTOCAST=none SMOKE_SECONDS=60 bash benchmarks/device_check.sh OUT_DIR
set -uo pipefail
OUT=${1:?usage: bash benchmarks/device_check.sh OUT_DIR}
PY=${PYTHON:-python}
SMOKE_SECONDS=${SMOKE_SECONDS:-150}
CPU_THREADS=${CPU_THREADS:-8}
DEVICE=${DEVICE:-cuda}
AUTOCAST=${AUTOCAST:-bf16}
export MUJOCO_GL=${MUJOCO_GL:-egl} HF_HUB_OFFLINE=1
mkdir -p "$OUT"
REPORT="$OUT/device_check.md"
cd "$(dirname "$0")/.."

if [ "$DEVICE" = cuda ] && ! $PY -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  msg="no CUDA device on $(hostname) ($($PY -c 'import torch; print("torch", torch.__version__)')): device check skipped"
  echo "$msg"
  echo "$msg" > "$REPORT"
  exit 0
fi

start=$(date +%s)
{
  echo "# Device check, $(date -u '+%Y-%m-%d %H:%M UTC')"
  echo
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null \
    | sed 's/^/GPU: /' || echo "GPU: none (DEVICE=$DEVICE)"
  echo "CPU: $(lscpu | sed -n 's/^Model name: *//p') ($(nproc) cores)"
  $PY -c 'import torch, torchrl; print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, torchrl {torchrl.__version__}")'
  echo
} > "$REPORT"

# 2. recipe smokes, all at once in the background
RECIPES="gcbc mbold mbold-images goplan tap tap-goal"
for r in $RECIPES; do
  (
    t0=$(date +%s)
    timeout "$SMOKE_SECONDS" $PY -m torchrl_goalplan.cli train "$r" --preset quick --device "$DEVICE" \
      --autocast "$AUTOCAST" --run-dir "$OUT/smoke/$r" --log-every 50 --checkpoint-every 500 \
      --stop-after 500 > "$OUT/smoke_$r.log" 2>&1
    echo "$? $(( $(date +%s) - t0 ))" > "$OUT/smoke_$r.rc"
  ) &
done

# 1. cuda tests, meanwhile
t0=$(date +%s)
$PY -m pytest -o addopts="" -m cuda -p no:cacheprovider -q -rfE --timeout=600 tests \
  > "$OUT/cuda_tests.log" 2>&1
tests_rc=$?
tests_s=$(( $(date +%s) - t0 ))
wait

{
  echo "## Tests marked cuda"
  echo
  echo "exit status $tests_rc in ${tests_s} s: $(grep -E '(passed|failed|skipped|deselected|no tests ran)' "$OUT/cuda_tests.log" | tail -1)"
  grep -E '^(FAILED|ERROR)' "$OUT/cuda_tests.log" | head -40 | sed 's/^/    /'
  echo
  echo "## Training smokes: quick preset, device $DEVICE, autocast $AUTOCAST, 500 steps or ${SMOKE_SECONDS} s"
  echo
  echo "| recipe | exit status | wall s | last logged step | updates/s (last window) |"
  echo "|---|---|---|---|---|"
  for r in $RECIPES; do
    read -r rc secs < "$OUT/smoke_$r.rc"
    ups="$OUT/smoke/$r/logs/scalars/updates_per_second.csv"
    last=$( [ -f "$ups" ] && tail -1 "$ups" | cut -d, -f1 || echo "-")
    rate=$( [ -f "$ups" ] && tail -1 "$ups" | cut -d, -f2 | xargs printf '%.1f' || echo "-")
    echo "| $r | $rc$( [ "$rc" = 124 ] && echo ' (time cap)') | $secs | $last | $rate |"
  done
  echo
  echo "## Planners at the papers' settings (best of 3 decisions; CPU with $CPU_THREADS threads)"
  echo
} >> "$REPORT"

# 3. planners, alone on the machine
$PY benchmarks/bench_planners_device.py --devices cuda cpu --envs 1 16 64 256 --cpu-max-envs 16 \
  --repeats 3 --bf16 --threads "$CPU_THREADS" --out "$OUT/planners.md" > "$OUT/planners.log" 2>&1 \
  && cat "$OUT/planners.md" >> "$REPORT" || { echo "planner benchmark failed:"; tail -20 "$OUT/planners.log"; } >> "$REPORT"

echo >> "$REPORT"
echo "Total: $(( $(date +%s) - start )) s" >> "$REPORT"
cat "$REPORT"
