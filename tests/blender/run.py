"""Runs the add-on test suite inside Blender:
``tools/blender -b --factory-startup --python-exit-code 1 --python tests/blender/run.py -- [pytest args]``.

Works the same with a real Blender ($BLENDER) and with the bpy module behind tools/blender.
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
try:
    import pytest
except ImportError:  # a real Blender's own Python: borrow pytest from the repo's environment
    sys.path += [str(p) for p in (REPO / ".venv" / "lib").glob("python3.*/site-packages")]
    import pytest
sys.path[:0] = [str(REPO), str(HERE), str(HERE.parent)]  # the repo's packages, the test helpers
args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
if not any(Path(a.split("::")[0]).exists() for a in args if not a.startswith("-")):
    args.append(str(HERE))  # default: this folder only, never the torch suite around it
sys.exit(pytest.main(["-p", "no:cacheprovider", "--rootdir", str(HERE), "-c", str(HERE / "pytest.ini"), *args]))
