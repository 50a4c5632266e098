#!/usr/bin/env bash
# Run the wm_core demo in the repo's .venv (created or updated first). Args go to wm_core.demo.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/tools/venv.sh"
PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}" exec "$root/.venv/bin/python" -m wm_core.demo "$@"
