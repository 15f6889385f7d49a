#!/usr/bin/env bash
# The prepared device run for the KITTI-preset model (issue 21: Recall@1 >= 95 % on held-out
# loop-route towns): simulate the training and validation towns on every CPU core, project
# them in parallel, fine-tune models/mptf_synthetic_kitti.pt's network on CUDA for
# GPU_TRAIN_MINUTES, whiten it, export it and score it against the shipped file on the
# validation towns (950, 951: never trained on; the held-out test towns are not touched
# here). Everything comes back in $OUT (or ./gpu_train_out): the new file
# mptf_synthetic_kitti.pt, summary.json (the two validation Recall@1, steps, minutes) and the
# training log. It fits one device call: about 9 minutes with the defaults.
#
#   device run: bench/gpu_train_kitti.sh                 (timeout_s 600)
#   here:       GPU_TRAIN_SMOKE=1 bench/gpu_train_kitti.sh (a few frames of town 11, validated on itself,
#               2 CPU steps: every stage runs; about 2 minutes on 2 cores)
#
# Settings (environment): GPU_TRAIN_MINUTES (default 4.5), GPU_TRAIN_LR (1e-4),
# GPU_TRAIN_WORK (scratch, default /tmp/gpu_train_kitti), MPTF_PYTHON (bench/pick_python.sh).
# Ship the file only after `mptf evaluate` on the held-out towns (models/README.md), run once.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(dirname "$here")"
out_dir="${OUT:-$repo/gpu_train_out}"
work="${GPU_TRAIN_WORK:-/tmp/gpu_train_kitti}"
minutes="${GPU_TRAIN_MINUTES:-4.5}"
lr="${GPU_TRAIN_LR:-1e-4}"
smoke="${GPU_TRAIN_SMOKE:-}"
jobs="$(nproc)"
mkdir -p "$out_dir" "$work"
cd "$repo"
. "$here/pick_python.sh"
pick_python "$repo"
[ -n "$python" ] || { echo "gpu_train_kitti: no Python with torch" >&2; exit 1; }
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
mptf() { "$python" -c 'import sys; from mptf_ros.cli.main import main; sys.argv[0] = "mptf"; main()' "$@"; }
device="$("$python" -c 'import torch; print("cuda" if torch.cuda.is_available() else "cpu")')"
if [ "$device" != cuda ] && [ -z "$smoke" ]; then
    echo "gpu_train_kitti: no CUDA here; GPU_TRAIN_SMOKE=1 runs the few-frame check on the CPU" >&2
    exit 1
fi
if [ -n "$smoke" ]; then  # frames, sessions, towns and steps of the check
    loop_frames=30; tour_frames=8; val_frames=30; loops="11"; tours="21"; vals="11"; steps="--max-steps 2 --steps-per-epoch 2"
    batch="--anchors 2 --positives 1 --extra-negatives 1"
else
    loop_frames=250; tour_frames=500; val_frames=250; loops="11 12 13 14 15 16 17 18 19 20"; tours="21 22 23 24 25 26"
    vals="950 951"; steps="--max-minutes $minutes --steps-per-epoch 200"; batch="--anchors 8 --positives 2 --extra-negatives 6"
fi
rm -rf "$work/towns" "$work/val" "$work/run"
start=$(date +%s)

# 1. Simulate (one process a town; the same commands as models/README.md, more towns).
{
    for s in $loops; do echo "--town-seed $s --frames $loop_frames --stride 2 --sessions 3 --out $work/towns/town_$s"; done
    for s in $tours; do echo "--town-seed $s --route tour --frames $tour_frames --stride 2 --sessions 1 --out $work/towns/tour_$s"; done
    for s in $vals; do echo "--town-seed $s --frames $val_frames --stride 3 --sessions 3 --out $work/val/town_$s"; done
} > "$work/simulate.args"
export -f mptf; export python
xargs -P "$jobs" -L 1 bash -c 'mptf simulate --sensor kitti --format kitti "$@" > /dev/null 2>&1 || { echo "simulate $* failed" >&2; exit 255; }' _ \
    < "$work/simulate.args"
echo "gpu_train_kitti: simulated in $(( $(date +%s) - start )) s" >&2

# 2. Project every session into the model's grid in parallel (mptf train would do it one by one).
"$python" - "$work" "$jobs" <<'EOF'
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from mptf_ros.datasets.synthetic import read_synthetic, town_dirs
from mptf_ros.model.export import read_model_sensor
from mptf_ros.training import InputCache

work, jobs = Path(sys.argv[1]), int(sys.argv[2])
grid = read_model_sensor("models/mptf_synthetic_kitti.pt")


def build(town: Path) -> None:
    for seq in read_synthetic(town):
        InputCache.open_or_build(seq, work / "cache", world=str(town.resolve()), progress=False, grid=grid)


towns = town_dirs(work / "towns") + town_dirs(work / "val")
with ProcessPoolExecutor(jobs) as pool:
    list(pool.map(build, towns))
EOF
echo "gpu_train_kitti: projected in $(( $(date +%s) - start )) s" >&2

# 3. Fine-tune, whiten, export.
val_db="$work/val/town_${vals%% *}"
# shellcheck disable=SC2086
mptf train --dataset synthetic --root "$work/towns" --val-root "$val_db" --val-step 1 --out "$work/run" \
    --cache "$work/cache" --init-weights models/mptf_synthetic_kitti.pt --device "$device" --lr "$lr" --min-gap-s 3 \
    $batch $steps --no-progress 2>&1 | tee "$out_dir/train.log"
best="$work/run/best.pt"; [ -f "$best" ] || best="$work/run/last.pt"
mptf whiten "$best" --root "$work/towns" --cache "$work/cache" --out "$work/run/whitened.pt" --device "$device" --no-progress
mptf export "$work/run/whitened.pt" "$out_dir/mptf_synthetic_kitti.pt" --half

# 4. Both files on the validation towns, as the node ranks.
for name in shipped new; do
    model=models/mptf_synthetic_kitti.pt; [ "$name" = new ] && model="$out_dir/mptf_synthetic_kitti.pt"
    mptf evaluate --dataset synthetic --root "$work/val" --model "$model" --out "$work/eval_$name" --no-progress --no-plots > /dev/null
done
"$python" - "$work" "$out_dir" "$(( $(date +%s) - start ))" <<'EOF'
import json
import sys
from pathlib import Path

work, out, seconds = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
recall = {n: json.loads((work / f"eval_{n}" / "metrics.json").read_text()) for n in ("shipped", "new")}
summary = {"validation_towns": sorted(p.name for p in (work / "val").iterdir()), "seconds": seconds,
           "recall_at_1": {n: m["recall@1"] for n, m in recall.items()}, "queries": recall["new"]["queries"]}
(out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
print(json.dumps(summary))
EOF
