#!/usr/bin/env bash
# The one short GPU run (about 3-5 minutes on an H100): the base preset's train step (batch 16, bf16,
# plain and MGDA), matches per second of EndoMatcher against LoFTR and DISK + LightGlue at 384 px, and
# build-sfm of a 150-frame 384 px clip with stage seconds (SIFT and ALIKED+LightGlue seeds).
# Prepare .gpu/ here first (benchmarks/gpu/gpu_prepare.sh), carry it, and run from the repo root:
#     bash benchmarks/gpu/gpu_all.sh            # results in $OUT (or ./gpu_results) as JSON and logs
# Without CUDA each script prints one line and exits with status 2; this script then exits 2 too.
set -uo pipefail
cd "$(dirname "$0")/../.."
RES=${OUT:-gpu_results}
mkdir -p "$RES"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if ls .gpu/whl/*.whl >/dev/null 2>&1; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
        .gpu/whl/*.whl && export PYTHONPATH="$PYTHONPATH:/tmp/site"
fi
[ -d .gpu/weights ] && export ENDOMIX_WEIGHTS_DIR="$PWD/.gpu/weights"
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')" | tee "$RES/env.txt"
rc=0
timeout 240 python3 benchmarks/gpu/gpu_train.py --steps 10 > "$RES/gpu_train.log" 2>&1 || rc=$?
tail -n 3 "$RES/gpu_train.log"
timeout 300 python3 benchmarks/gpu/gpu_match.py --pairs 20 --json > "$RES/gpu_match.json" 2> "$RES/gpu_match.log" || rc=$?
tail -n 3 "$RES/gpu_match.log"
# build-sfm with the SIFT and ALIKED+LightGlue seeds, seconds per stage (issue 17; needs pycolmap)
timeout 420 python3 benchmarks/gpu/gpu_sfm.py > "$RES/gpu_sfm.json" 2> "$RES/gpu_sfm.log" || rc=$?
tail -n 3 "$RES/gpu_sfm.log"; cat "$RES/gpu_sfm.json"
# Peak memory of the base train step at 384 px, batch 16, bf16, two-domain MGDA (about 2 minutes more): with
# activation checkpointing in 1, 2 and 4 micro-batches (pipelines/train_base_24gb.toml uses 4), and without
# it. Prints whether each peak fits a 24 GB card (issue 21).
timeout 300 python3 benchmarks/speed/bench_train_memory.py --device cuda --bf16 --batches 16 --domains 2 \
    --checkpointing on --accumulate 1,2,4 --json-out "$RES/gpu_train_memory.json" > "$RES/gpu_train_memory.log" 2>&1 \
    || rc=$?
timeout 120 python3 benchmarks/speed/bench_train_memory.py --device cuda --bf16 --batches 16 --domains 2 \
    --checkpointing off --json-out "$RES/gpu_train_memory_off.json" >> "$RES/gpu_train_memory.log" 2>&1 || rc=$?
grep -E "^measured|no CUDA|failed" "$RES/gpu_train_memory.log"
exit $rc
