#!/usr/bin/env bash
# Reproduces the bundled default model (wm_core/assets/default_model) from a fresh clone: renders
# the synthetic data, trains both curriculum stages, packs the weights in bf16 and evaluates them on
# the held-out split (report in runs/default_eval). About an hour on a 2-core CPU.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source tools/venv.sh
for split in "train 64" "test 12"; do
    set -- $split
    tools/blender -b --python-exit-code 1 --python tools/synth.py -- --out data/synth --split "$1" --scenes "$2" \
        --views 8 --seed 0 --width 160 --height 120 --samples 4
done
.venv/bin/python -m wm_core train configs/train_default_geometry.json
.venv/bin/python -m wm_core train configs/train_default_gaussians.json
.venv/bin/python -c "import torch, wm_core; wm_core.save_pretrained(wm_core.load_pretrained('runs/default_gaussians/checkpoint'), 'wm_core/assets/default_model', dtype=torch.bfloat16)"
.venv/bin/python -m wm_core eval --data data/synth --split test --model wm_core/assets/default_model --out runs/default_eval --views 4
.venv/bin/python tools/model_card.py
