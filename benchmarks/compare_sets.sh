#!/usr/bin/env bash
# Run each benchmark on every dependency set, interleaved (old, new, old, new, ...), so each
# old/new pair is measured in one go on the same machine. Outputs go to OUT (one file per run).
#
#   bash benchmarks/compare_sets.sh OUT [VENV ...]
#   ONLY="bench_cem bench_tap_planner" ROUNDS=3 bash benchmarks/compare_sets.sh OUT
#
# VENVs default to the CI's venvs, .venv-py311 and .venv-py312 (`bash .ci/run` makes them).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:?usage: compare_sets.sh OUT [VENV ...]}"
shift
if (( $# )); then venvs=("$@"); else venvs=(.venv-py311 .venv-py312); fi
rounds="${ROUNDS:-2}"
mkdir -p "$out"
export MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1
grep -m1 "model name" /proc/cpuinfo | tee "$out/cpu.txt"

# name | arguments (small enough that one round of all five takes a few minutes)
benches=(
    "bench_goal_sampling|--size 200000 --batch 4096 --iters 10 --repeats 3"
    "bench_cem|--repeats 3 --calls 3 --batches 1 16"
    "bench_goplan_planner|--repeats 5 --envs 1 16"
    "bench_tap_planner|--repeats 3 --envs 1 16 --old-repeats 1 --skip-old-above 1"
    "bench_collection|--envs FetchReach-v4 reach-v3 --num-envs 1 --steps 400 --episodes 8 --no-parallel"
)
for entry in "${benches[@]}"; do
    name="${entry%%|*}"
    if [[ -n "${ONLY:-}" && " $ONLY " != *" $name "* ]]; then continue; fi
    read -r -a args <<< "${entry#*|}"
    for round in $(seq 1 "$rounds"); do
        for venv in "${venvs[@]}"; do
            tag="$(basename "$venv" | sed 's/^\.venv-//')"
            log="$out/$name-$tag-$round.txt"
            echo "== $name $tag round $round"
            "$venv/bin/python" -c "from torchrl_goalplan import compat; print(compat.versions())" > "$log"
            start=$(date +%s)
            "$venv/bin/python" "benchmarks/$name.py" "${args[@]}" >> "$log" 2>&1
            echo "wall: $(( $(date +%s) - start )) s" >> "$log"
        done
    done
done
echo "outputs in $out"
