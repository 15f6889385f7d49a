# Sourced by the device scripts (gpu_check.sh, gpu_train_kitti.sh): pick_python REPO sets
# $python to $MPTF_PYTHON if set, else the first of REPO/.venv/bin/python and python3 whose
# torch sees CUDA, else the first that imports torch at all (GPU images ship torch in
# python3); empty when none does.

probe() {  # prints "cuda" or "cpu" when $1 imports torch and numpy, nothing otherwise
    "$1" -c 'import numpy, torch; print("cuda" if torch.cuda.is_available() else "cpu")' 2>/dev/null | tail -n 1
}

pick_python() {
    python=""
    if [ -n "${MPTF_PYTHON:-}" ]; then
        python="$MPTF_PYTHON"
        return
    fi
    local first="" candidate kind
    for candidate in "$1/.venv/bin/python" python3; do
        command -v "$candidate" >/dev/null 2>&1 || continue
        kind="$(probe "$candidate")"
        [ -n "$kind" ] || continue
        [ -n "$first" ] || first="$candidate"
        if [ "$kind" = cuda ]; then python="$candidate"; return; fi
    done
    python="$first"
}
