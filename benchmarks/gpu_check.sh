#!/usr/bin/env bash
# The first checks on a CUDA machine (issue 18 and the distributed issue): what the CPU
# sessions could only mock. Each step is bounded by `timeout`; the limits add up to 590 s,
# under the device tool's 10 minutes a command (most steps take far less). From the
# repository root:
#
#     bash benchmarks/gpu_check.sh                  # results in gpu-check/
#
# The interpreter: $PY, else .venv/bin/python where `make setup` made one (a CUDA torch), else
# python3 (a machine with torch, click, rich, opencv, matplotlib, scipy and pytest installed,
# and no package registry: xres runs from this checkout through PYTHONPATH, not installed).
# The official fixtures: $XRES_SHARED (default ../shared).
#
# On this workplace's device tool (a bare machine; ../shared does not travel, 8 files come
# back): once here, `cp -r ../shared .gpu-shared && echo /.gpu-shared/ >> .git/info/exclude`,
# then run with carry [".gpu-shared"] and the command
#
#     XRES_SHARED=.gpu-shared bash benchmarks/gpu_check.sh
#
# with timeout_s 600 ($OUT is set there: the results go into it). Results: summary.txt (each
# step's outcome and last lines, written as each ends), bench.json, two-stage.json,
# torchrun-2.json and logs.tar.gz (every log, made at the end).
#
# Steps: the interpreter and the GPU (stops at once where CUDA or xres is missing); the
# CUDA-parametrised tests; the device, placement and distributed tests; the matcher benchmark
# at 720..3840 px (dense reference up to 1200 px); a two-stage sweep (--devices
# cuda:0,cuda:0); a 2-process torchrun sweep on one GPU (gloo group, both ranks on cuda:0)
# whose rows must equal the two-stage sweep's; then a single-process --device cuda resume of
# the torchrun run, which must find every row stored (the device is one identity).
#
# A rehearsal on a CPU machine (the same steps, tiny; tests/test_gpu_check.py runs it):
#     DEVICE=cpu RES=160 BENCH_RES=256 SYNTH_SIZE=160 SYNTH_SEQUENCES=1 SKIP_TESTS=1 \
#         bash benchmarks/gpu_check.sh
set -u -o pipefail

if [ -z "${PY:-}" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this checkout's xres, installed or not
export PYTHONUNBUFFERED=1
export XRES_SHARED=${XRES_SHARED:-../shared}
OUT=${OUT:-gpu-check}
DEVICE=${DEVICE:-cuda}  # cpu: a rehearsal of the steps (no CUDA tests, no GPU)
RES=${RES:-720,1200}
BENCH_RES=${BENCH_RES:-720,1600,2400,3840}
SYNTH_SIZE=${SYNTH_SIZE:-640}
SYNTH_SEQUENCES=${SYNTH_SEQUENCES:-2}
SKIP_TESTS=${SKIP_TESTS:-0}
WORK=$(mktemp -d "${TMPDIR:-/tmp}/gpu-check.XXXXXX")  # logs and runs; bundled into $OUT
mkdir -p "$OUT"
SUMMARY="$OUT/summary.txt"  # written as the steps end: a run killed at its limit keeps it
: >"$SUMMARY"
if [ "$DEVICE" = cuda ]; then ONE=cuda:0; else ONE=$DEVICE; fi
failed=0

step() {  # step LIMIT_S NAME COMMAND...: run it under timeout, log to $WORK/NAME.log
    local limit=$1 name=$2
    shift 2
    local start=$SECONDS status=0
    timeout --kill-after=10 "$limit" "$@" >"$WORK/$name.log" 2>&1 || status=$?
    {
        if [ "$status" -eq 0 ]; then
            echo "== $name: ok in $((SECONDS - start)) s (at most $limit)"
        else
            echo "== $name: FAILED (exit $status) after $((SECONDS - start)) s (at most $limit)"
        fi
        tail -n 6 "$WORK/$name.log" | sed 's/^/   | /'
    } | tee -a "$SUMMARY"
    [ "$status" -eq 0 ] || failed=1
    return "$status"
}

finish() {  # every log in one file: at most 5 files under $OUT in all
    tar -czf "$OUT/logs.tar.gz" -C "$WORK" --exclude runs --exclude syn . 2>/dev/null
    if [ "$failed" -ne 0 ]; then
        echo "gpu_check: some steps FAILED (summary and logs in $OUT/)"
        exit 1
    fi
    echo "gpu_check: every step passed (summary and logs in $OUT/)"
    exit 0
}

# 1. the interpreter and the device: nothing else is worth running without them
step 30 env "$PY" - "$DEVICE" <<'EOF' || finish
import platform, sys
import torch
import xres
from xres.devices import parse_device

print("python", platform.python_version(), sys.executable)
print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())
print("xres", xres.__version__, xres.__file__)
device = parse_device(sys.argv[1])  # refuses cuda where it is not available, in one line
if device.type == "cuda":
    props = torch.cuda.get_device_properties(device)
    print("device", props.name, f"{props.total_memory / 2**30:.1f} GiB")
else:
    print("device", device, "(a rehearsal: no GPU)")
EOF
if [ "$DEVICE" = cuda ]; then
    step 15 gpu nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
fi
if [ "$SKIP_TESTS" != 1 ]; then
    step 120 tests-cuda "$PY" -m pytest -q -x -p no:cacheprovider -k cuda tests/test_model.py \
        tests/test_fast.py tests/test_oracle.py
    step 60 tests-devices "$PY" -m pytest -q -x -p no:cacheprovider tests/test_devices.py \
        tests/test_placement.py tests/test_distributed.py -m "not slow"
fi
step 140 bench "$PY" benchmarks/bench_matcher.py --device "$DEVICE" \
    --resolutions "$BENCH_RES" --reference-max 1200 --json "$OUT/bench.json"
step 20 synth "$PY" -m xres synth "$WORK/syn" --sequences "$SYNTH_SEQUENCES" --size "$SYNTH_SIZE" \
    || finish
step 70 sweep-two-stage "$PY" -m xres sweep --dataset synthetic --root "$WORK/syn" \
    --devices "$ONE,$ONE" --resolutions "$RES" --runs-dir "$WORK/runs" \
    --run-name two-stage --json "$OUT/two-stage.json"
step 80 torchrun-2 "$PY" -m torch.distributed.run --standalone --nproc-per-node 2 \
    -m xres sweep --dataset synthetic --root "$WORK/syn" --device "$ONE" \
    --resolutions "$RES" --runs-dir "$WORK/runs" --run-name torchrun-2 \
    --json "$OUT/torchrun-2.json"
cat >"$WORK/rows.py" <<'EOF'
import json, sys
from xres.store import RunStore

def rows(folder, timed=False):
    with RunStore.open(folder) as store:
        return store.manifest["device"], [
            [r.resolution, r.pair, r.status, r.n_matches, list(r.correct)]
            + ([r.seconds] if timed else []) for r in store.rows()
        ]

if sys.argv[1] == "same":  # same FOLDER_A FOLDER_B DEVICE SNAPSHOT
    (dev_a, a), (dev_b, b) = rows(sys.argv[2]), rows(sys.argv[3])
    print(f"devices recorded: {dev_a}, {dev_b}; rows: {len(a)}, {len(b)}")
    assert dev_a == dev_b == sys.argv[4], (dev_a, dev_b)
    assert a == b and a, "the two-stage and the torchrun rows differ"
    with open(sys.argv[5], "w") as f:
        json.dump(rows(sys.argv[3], timed=True)[1], f)
    print("the same rows")
else:  # kept FOLDER SNAPSHOT: the resume found every row stored (none matched again)
    now = rows(sys.argv[2], timed=True)[1]
    with open(sys.argv[3]) as f:
        assert now == json.load(f), "the resume matched rows again"
    print(f"every row kept as stored: {len(now)}")
EOF
step 15 same-rows "$PY" "$WORK/rows.py" same "$WORK/runs/two-stage" "$WORK/runs/torchrun-2" \
    "$DEVICE" "$WORK/torchrun-rows.json"
step 25 resume-single "$PY" -m xres sweep --device "$DEVICE" --resume "$WORK/runs/torchrun-2"
step 15 resume-kept "$PY" "$WORK/rows.py" kept "$WORK/runs/torchrun-2" "$WORK/torchrun-rows.json"
finish
