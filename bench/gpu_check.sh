#!/usr/bin/env bash
# The one prepared GPU check: the CUDA-marked tests, the precision of the device
# pipeline and the GPU benchmarks (mptf bench preprocess / model / pipeline on CUDA), in under
# 5 minutes, as one JSON file: $OUT/gpu_check.json when OUT is set, else gpu_check.json beside
# this script. Exits 0 on a machine without CUDA (the JSON says "status": "no CUDA"), 1 when a
# section failed.
#
# Runs from a fresh copy of the working tree on a bare machine. Python: $MPTF_PYTHON if set,
# else the first of .venv/bin/python and python3 whose torch sees CUDA, else the first that
# imports torch at all (GPU images ship torch in python3); with none, `make install` builds
# .venv (needs the package registries; GPU_CHECK_NO_INSTALL=1 forbids it). The repository is
# put on PYTHONPATH, so no `pip install -e .` is needed. Wheels in .whl/ (for example faiss-cpu
# for the pipeline bench on an image without it) are installed into a temporary folder first.
# GPU_CHECK_BUDGET_S (default 270) bounds the sections' wall-clock time.
set -u
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(dirname "$here")"
out_dir="${OUT:-$here}"
json="$out_dir/gpu_check.json"
budget="${GPU_CHECK_BUDGET_S:-270}"
mkdir -p "$out_dir"
cd "$repo" || exit 1

fail_json() {  # no Python could run the check: say why, in the same file
    printf '{\n  "check": "bench/gpu_check.sh",\n  "status": "%s",\n  "cuda": null,\n  "error": "%s"\n}\n' "$1" "$2" > "$json"
    echo "gpu_check: $2; wrote $json" >&2
}

. "$here/pick_python.sh"
pick_python "$repo"
if [ -z "$python" ]; then
    if ! nvidia-smi -L >/dev/null 2>&1; then
        fail_json "no CUDA" "no CUDA: no Python with torch here and nvidia-smi finds no GPU; no GPU figure measured"
        exit 0
    fi
    if [ -n "${GPU_CHECK_NO_INSTALL:-}" ]; then
        fail_json "no torch" "a GPU but no Python with torch, and GPU_CHECK_NO_INSTALL is set"
        exit 1
    fi
    echo "gpu_check: no Python with torch; building .venv with make install" >&2
    if ! make install >&2; then
        fail_json "install failed" "make install failed (are the package registries reachable?)"
        exit 1
    fi
    python="$repo/.venv/bin/python"
fi
echo "gpu_check: using $python" >&2

site=""
if compgen -G "$repo/.whl/*.whl" >/dev/null; then
    site="$(mktemp -d)"
    "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "$repo"/.whl/*.whl >&2 \
        || echo "gpu_check: installing the wheels in .whl/ failed; going on without them" >&2
fi
export PYTHONPATH="$repo${site:+:$site}${PYTHONPATH:+:$PYTHONPATH}"

# The driver rewrites the JSON after every section; the outer timeout only guards a hang.
timeout --kill-after=10 "$((budget + 25))" "$python" -m mptf_ros.bench.gpu_check --out "$json" --budget-s "$budget"
rc=$?
if [ ! -s "$json" ]; then
    fail_json "crashed" "python -m mptf_ros.bench.gpu_check exited $rc without writing the JSON"
    exit 1
fi
if [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
    echo "gpu_check: the driver ran past its time limit; $json holds the sections it finished" >&2
fi
exit "$rc"
