#!/usr/bin/env bash
# The first checks on a CUDA machine (issues 22 and the performance issue): what the CPU
# sessions could only mock. Each step is bounded by `timeout`; the limits add up to under
# 10 minutes on one H100. Run from the repository root after `make setup` (with a CUDA torch):
#
#     bash benchmarks/gpu_check.sh            # logs and JSON in gpu-check/
#
# Steps: the CUDA-parametrised tests; the device, placement and distributed tests; the
# matcher benchmark at 720..3840 px (dense reference up to 1200 px); a two-stage sweep
# (--devices cuda:0,cuda:0); a 2-process torchrun sweep on one GPU (gloo group, both ranks on
# cuda:0) whose rows must equal the two-stage sweep's; then a single-process --device cuda
# resume of the torchrun run, which must find every row stored (the device is one identity).
set -u -o pipefail

PY=${PY:-.venv/bin/python}
OUT=${OUT:-gpu-check}
export XRES_SHARED=${XRES_SHARED:-../shared}
RES=${RES:-720,1200}
mkdir -p "$OUT"
failed=0

step() {  # step LIMIT_S NAME COMMAND...: run it under timeout, log to $OUT/NAME.log
    local limit=$1 name=$2
    shift 2
    echo "== $name (at most ${limit} s)"
    local start=$SECONDS
    if timeout --kill-after=10 "$limit" "$@" >"$OUT/$name.log" 2>&1; then
        echo "   ok in $((SECONDS - start)) s"
    else
        echo "   FAILED (exit $?) after $((SECONDS - start)) s; see $OUT/$name.log"
        failed=1
    fi
    tail -n 4 "$OUT/$name.log" | sed 's/^/   | /'
}

step 15 gpu nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
step 120 tests-cuda "$PY" -m pytest -q -x -k cuda tests/test_model.py tests/test_fast.py \
    tests/test_oracle.py
step 60 tests-devices "$PY" -m pytest -q -x tests/test_devices.py tests/test_placement.py \
    tests/test_distributed.py -m "not slow"
step 150 bench "$PY" benchmarks/bench_matcher.py --device cuda \
    --resolutions 720,1600,2400,3840 --reference-max 1200 --json "$OUT/bench.json"
step 30 synth "$PY" -m xres synth "$OUT/syn" --sequences 2 --size 640
rm -rf "$OUT/runs"
step 75 sweep-two-stage "$PY" -m xres sweep --dataset synthetic --root "$OUT/syn" \
    --devices cuda:0,cuda:0 --resolutions "$RES" --runs-dir "$OUT/runs" \
    --run-name two-stage --json "$OUT/two-stage.json"
step 90 torchrun-2 "$PY" -m torch.distributed.run --standalone --nproc-per-node 2 \
    -m xres sweep --dataset synthetic --root "$OUT/syn" --device cuda:0 \
    --resolutions "$RES" --runs-dir "$OUT/runs" --run-name torchrun-2 \
    --json "$OUT/torchrun-2.json"
step 20 same-rows "$PY" - "$OUT/runs/two-stage" "$OUT/runs/torchrun-2" <<'EOF'
import sys
from xres.store import RunStore

def rows(folder):
    with RunStore.open(folder) as store:
        return store.manifest["device"], [(r.resolution, r.pair, r.status, r.n_matches,
                                           tuple(r.correct)) for r in store.rows()]

(dev_a, a), (dev_b, b) = rows(sys.argv[1]), rows(sys.argv[2])
print(f"devices recorded: {dev_a}, {dev_b}; rows: {len(a)}, {len(b)}")
assert dev_a == dev_b == "cuda", (dev_a, dev_b)
assert a == b and a, "the two-stage and the torchrun rows differ"
EOF
step 30 resume-single "$PY" -m xres sweep --device cuda --resume "$OUT/runs/torchrun-2"

if [ "$failed" -ne 0 ]; then
    echo "gpu_check: some steps FAILED (logs in $OUT/)"
    exit 1
fi
echo "gpu_check: every step passed (logs in $OUT/)"
