#!/usr/bin/env bash
# The GPU check, one prepared command: on a CUDA machine with JAX (and its CUDA plugin)
# installed and evoac's other dependencies carried as wheels, it runs the eppo suite at 100
# seeds and the throughput benchmark at 1000 seeds, and writes their tables under OUT.
#
#   WHEELS=.whl benchmarks/gpu_check.sh OUT   # pip-installs .whl/*.whl first, offline
#   GPU_CHECK_TINY=1 benchmarks/gpu_check.sh /tmp/gpu-check   # tiny budgets: tries it on CPU
#
# OUT (default $OUT, else gpu-check) gets device.txt (card, driver, JAX devices), suite/ (the
# suite's run directories, suite.md and figures), THROUGHPUT.md and log.txt. Each part has
# its own time limit so that the whole stays under 8 minutes; a part cut short says so in
# log.txt and the rest still runs.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-gpu-check}}
mkdir -p "$out"
log="$out/log.txt"
if [ -n "${WHEELS:-}" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/evoac-site "$WHEELS"/*.whl || exit 1
  export PYTHONPATH=/tmp/evoac-site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD/src${PYTHONPATH:+:$PYTHONPATH}
export EVOAC_COMPILATION_CACHE=${EVOAC_COMPILATION_CACHE:-/tmp/evoac-gpu-cache}
export PYTHONUNBUFFERED=1

if [ -n "${GPU_CHECK_TINY:-}" ]; then
  suite=(--seeds 2 --max-steps 12000 --envs MountainCarContinuous-v0)
  throughput=(--quick --seeds 2 --algos a2c --no-default-eval)
  suite_limit=300 throughput_limit=300
else
  suite=(--seeds 100)
  throughput=(--quick --seeds 1000 --algos a2c,es,ea2c,ppo --no-default-eval)
  suite_limit=300 throughput_limit=170
fi

{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader \
    2>/dev/null || echo "nvidia-smi: none (no NVIDIA GPU visible)"
  python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
} | tee "$out/device.txt"

part() {  # LIMIT NAME COMMAND...: run COMMAND with a time limit, its output into the log
  local limit=$1 name=$2 start=$SECONDS
  shift 2
  echo "== $name: $*" | tee -a "$log"
  timeout "$limit" "$@" >>"$log" 2>&1
  local rc=$?
  [ $rc -eq 124 ] && echo "== $name: cut at its ${limit} s limit" | tee -a "$log"
  echo "== $name: exit $rc after $((SECONDS - start)) s" | tee -a "$log"
}

part "$suite_limit" suite python3 -m evoac reproduce --suite eppo "${suite[@]}" \
  --out "$out/suite" --quiet
part "$throughput_limit" throughput python3 benchmarks/throughput.py "${throughput[@]}" \
  --out "$out/THROUGHPUT.md"
echo "tables: $out/suite/suite.md $out/THROUGHPUT.md" | tee -a "$log"
