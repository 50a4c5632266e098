#!/usr/bin/env bash
# Run the test suite in the repo's .venv (created or updated first). Extra args go to pytest.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source tools/venv.sh --blender
exec .venv/bin/python -m pytest -q tests "$@"
