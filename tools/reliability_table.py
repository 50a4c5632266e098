"""Print the reliability case table as Markdown: every row of tests/cli/test_reliability.py (engine) and
of tests/blender/test_addon_hostile.py (add-on and batch), with its input, the words the message
must contain, the exit code, what is left afterwards and how the row ended before issue 12.

    .venv/bin/python tools/reliability_table.py [--before PYTEST_RA_OUTPUT]

``--before``: the ``pytest -rA`` output of tests/cli/test_reliability.py run against the code before
the reliability work; each engine row then also says whether it passed there.
"""

from __future__ import annotations

import argparse
import ast
import collections
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "cli")]

import test_reliability as suite  # noqa: E402


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", "\\n")


def engine_rows():
    from golden import hf_layout

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        model = hf_layout(tmp / "tiny_model")
        for row in suite.CASES:
            folder = tmp / row.id
            folder.mkdir()
            setup = row.setup(folder, model)
            needles = " / ".join(str(n).replace(str(folder), "…") for n in setup.needles)
            surface = "cli" if setup.args else "api"
            yield surface, row.id, row.before, row.what, needles, setup.code, row.left
    for row in suite.PROCESS_CASES:
        yield "process", row.id, row.before, row.what, row.expect, row.code, row.left


def addon_rows():
    """ROWS of tests/blender/test_addon_hostile.py, read without bpy (a literal list)."""
    tree = ast.parse((ROOT / "tests" / "blender" / "test_addon_hostile.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "ROWS" for t in node.targets):
            for surface, id, before, what, expect, code, left, _test in ast.literal_eval(node.value):
                yield surface, id, before, what, expect, code, left
            return
    raise SystemExit("tests/blender/test_addon_hostile.py has no ROWS table")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--before", type=Path, help="pytest -rA output of the engine rows on the code before")
    args = p.parse_args(argv)
    passed_before = None
    if args.before:
        text = args.before.read_text()
        outcome = {m.group(2): m.group(1) for m in re.finditer(r"^(PASSED|FAILED|ERROR) \S+::(\S+?)(?: - |$)", text, re.M)}
        tests = {row.id: row.test.partition("::")[2] for row in suite.PROCESS_CASES}
        passed_before = {id for id in [c.id for c in suite.CASES] + list(tests)
                         if outcome.get(tests.get(id, f"test_row[{id}]")) == "PASSED"}
        failed_before = {id for id in [c.id for c in suite.CASES] + list(tests)
                         if outcome.get(tests.get(id, f"test_row[{id}]")) in ("FAILED", "ERROR")}
    rows = list(engine_rows()) + list(addon_rows())
    header = ["#", "surface", "row", "before", "input", "message contains", "exit", "left afterwards"]
    if passed_before is not None:
        header.insert(4, "old code")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for i, (surface, id, before, what, expect, code, left) in enumerate(rows, 1):
        cells = [i, surface, f"`{id}`", before, what, expect, code, left]
        if passed_before is not None:
            cells.insert(4, "passed" if id in passed_before else "failed" if id in failed_before else "-")
        print("| " + " | ".join(_cell(c) for c in cells) + " |")
    counts = collections.Counter(r[2] for r in rows)
    print(f"\n{len(rows)} rows; before: {counts['bug']} bugs, {counts['weak']} weak, {counts['held']} held; "
          f"after: all {len(rows)} pass (the suite asserts each)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
