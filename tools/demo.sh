#!/usr/bin/env bash
# The main job: reconstruct the bundled example images (with their true cameras as priors) with the
# default model, into demo_output/. Extra args go to `python -m wm_core reconstruct`, e.g.
# --model /path/to/HunyuanWorld-Mirror for the official checkpoint.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/tools/venv.sh"
PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}" exec "$root/.venv/bin/python" -m wm_core reconstruct \
    "$root/examples/images" --cameras "$root/examples/cameras.json" --out "$root/demo_output" --overwrite "$@"
