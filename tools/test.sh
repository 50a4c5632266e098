#!/usr/bin/env bash
# Run the test suite in the repo's .venv (created or updated first). Extra args go to pytest.
#   tools/test.sh          everything: tests/unit, tests/golden, tests/cli and every Blender of the matrix
#                          (the 25 slowest tests listed at the end)
#   tools/test.sh --fast   the inner loop: tests/unit and tests/golden without the tests marked slow
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
if [[ "${1:-}" == "--fast" ]]; then
    shift
    source tools/venv.sh
    exec .venv/bin/python -m pytest -q tests/unit tests/golden -m "not slow" "$@"
fi
source tools/venv.sh --blender
exec .venv/bin/python -m pytest -q --durations=25 tests "$@"
