#!/usr/bin/env bash
# On a CUDA machine: the tests of the PyTorch paths on the GPU (tests/test_cuda.py
# against the CPU references), the radiance and sparse-conv suites, and the
# quick fit benchmarks on the PyTorch path on CUDA; one summary at the end.
# Budget: at most 8 minutes (each part has its own timeout).
#
#   scripts/gpu_check.sh            # uses python3 (a CUDA build of torch)
#   PY=/path/to/python scripts/gpu_check.sh
#
# The interpreter needs torch with CUDA plus this project's dependencies
# (open3d, opencv-python-headless, scikit-image, scipy, pytest); on a machine
# without network, carry them as wheels and install them first. Exit status:
# 0 all parts passed, 1 a part failed, 2 no CUDA device or missing packages.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
OUTDIR=${OUTDIR:-outputs/gpu_check}
mkdir -p "$OUTDIR"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1

"$PY" -c "import torch, sys; ok = torch.cuda.is_available(); print('torch', torch.__version__, '|', torch.cuda.get_device_name(0) if ok else 'no CUDA device'); sys.exit(0 if ok else 2)" || exit 2
"$PY" -c "import open3d, cv2, skimage, scipy, pytest" || { echo "gpu_check: missing packages (see the header of this script)"; exit 2; }

status=0
run() {  # name, timeout seconds, command...
    local name=$1 limit=$2; shift 2
    local t0=$SECONDS
    timeout "$limit" "$@" >"$OUTDIR/$name.log" 2>&1
    local rc=$?
    [ $rc -eq 0 ] || status=1
    echo "$name: exit $rc in $((SECONDS - t0)) s ($(tail -n 1 "$OUTDIR/$name.log"))" >>"$OUTDIR/summary.txt"
}
: >"$OUTDIR/summary.txt"
run cuda_tests 120 "$PY" -m pytest tests/test_cuda.py -q -p no:cacheprovider
run torch_path_tests 180 env PERFCEPTION_NO_KERNEL=1 "$PY" -m pytest tests/radiance tests/learn/test_sparse_conv.py -q -p no:cacheprovider
run fit_quality_cuda 180 "$PY" bench/fit_quality.py --json --device cuda --only lego
echo "== gpu_check summary =="
cat "$OUTDIR/summary.txt"
"$PY" - "$OUTDIR/fit_quality_cuda.log" <<'PY'
import json, sys
try:
    text = open(sys.argv[1]).read()
    r = json.loads(text[text.index("{"):])
except (OSError, ValueError):
    sys.exit(0)
for name, m in r.items():
    print(f"{name}: PSNR {m['psnr_mean']:.2f} dB, {m['seconds']:.0f} s end to end, {m['train_seconds']:.0f} s training, {m['steps']} steps")
PY
exit $status
