#!/usr/bin/env bash
# One self-contained call of the sim research on a bare accelerator machine: install the wheels carried in .whl/
# (only those whose module the image lacks), run scripts/experiments/sim_research.py with the given arguments,
# and pack the new result JSONs, the packed exports, the job logs and a GPU utilisation trace into one tarball
# $OUT/sim_research.tgz (OUT defaults to runs/sim_research/out).
#   bash scripts/experiments/on_gpu_machine.sh run --only 'exp1_*' --budget-s 480 --jobs 10
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-runs/sim_research/out}"
mkdir -p "$OUT"
t0=$(date +%s)
if compgen -G ".whl/*.whl" >/dev/null; then
  need=()
  for w in .whl/*.whl; do
    m=$(basename "$w" | cut -d- -f1 | tr 'A-Z' 'a-z')
    case "$m" in mujoco_mjx) m=mujoco.mjx ;; pyopengl) m=OpenGL ;; tensorboardx) m=tensorboardX ;; esac
    python3 -c "import $m" 2>/dev/null || need+=("$w")
  done
  if [ "${#need[@]}" -gt 0 ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site "${need[@]}" || exit 3
  fi
  export PYTHONPATH="/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"  # the checkout, not installed on the bare machine
mkdir -p runs/sim_research
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
echo "install: $(( $(date +%s) - t0 )) s"
(command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv -l 5 \
  > runs/sim_research/gpu_util.csv 2>/dev/null) &
smi=$!
mkdir -p runs/sim_research
python3 scripts/experiments/sim_research.py "$@" --summary runs/sim_research/summary.json 2>&1 | tee runs/sim_research/driver.log
rc=${PIPESTATUS[0]}
kill "$smi" 2>/dev/null
results=$(python3 - "$@" <<'PY'
import sys
args = sys.argv[1:]
print(args[args.index("--results") + 1] if "--results" in args else "results/sim_research")
PY
)
tar czf "$OUT/sim_research.tgz" "$results" runs/sim_research/summary.json runs/sim_research/driver.log \
  runs/sim_research/gpu_util.csv runs/sim_research/work/logs 2>/dev/null
echo "total: $(( $(date +%s) - t0 )) s, rc $rc"
exit "$rc"
