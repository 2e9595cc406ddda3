#!/usr/bin/env bash
# The planner's CUDA checks (issue 10) as one prepared run, for a machine with a CUDA GPU.
#
#   bench/gpu_check.sh OUTDIR            (from the repository root; about 3-5 minutes)
#
# What it needs there: a Python whose torch sees the GPU. The library itself needs only
# numpy, torch, pydantic and gymnasium; where pydantic or gymnasium are missing (GPU images
# often ship torch without them) and nothing can be fetched, download their wheels on a
# machine that can and point CASRL_WHEELS at the folder:
#
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#     --implementation cp --platform manylinux_2_17_x86_64 -d WHEELS \
#     pydantic==2.14.4 pydantic-core==2.50.5 annotated-types==0.8.0 \
#     typing-inspection==0.4.5 gymnasium==1.4.0 farama-notifications==0.0.6
#
# Nothing is installed into the project: the repository goes on PYTHONPATH, the wheels into
# a private folder. Every step writes its own log to OUTDIR and a failing step does not stop
# the next one, so one run answers every question it can:
#   1. tests/test_cuda.py: the same plans as on the CPU, no host sync inside the rollout;
#   2. the study preset on the GPU, with the reference configuration in the same run (ratio);
#   3. the reference configuration's rate against the same-run matmul, fp32 and bf16.
set -uo pipefail
out=${1:?usage: bench/gpu_check.sh OUTDIR}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
if [ -n "${CASRL_WHEELS:-}" ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/casrl-site "$CASRL_WHEELS"/*.whl || exit 1
  export PYTHONPATH="/tmp/casrl-site:${PYTHONPATH:-}"
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}"

step() {  # step NAME COMMAND...: run, log to OUTDIR/NAME.txt, report the exit status
  local name=$1; shift
  echo "== $name: $*"
  "$@" > "$out/$name.txt" 2>&1
  local rc=$?
  tail -n 3 "$out/$name.txt"
  echo "== $name: exit $rc"
}

step gpu python3 -c "import torch; print(torch.__version__, torch.version.cuda, torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '-')"
step test-cuda python3 -m pytest -q -rs -p no:cacheprovider tests/test_cuda.py
step study-bench python3 bench/planning.py --device cuda --planner study --threads 1 --dtype float32 --steps 10 --reference-steps 3
step reference-bench python3 bench/planning.py --device cuda --threads 1 --dtype float32 bfloat16 --steps 3
