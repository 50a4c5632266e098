"""Where things are, for every tier of the suite (tests/unit, tests/golden, tests/cli)."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the repository root
EXAMPLES = REPO / "examples" / "images"
