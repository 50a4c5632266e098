"""wm_core.contract: the command line a Request makes is the CLI's, stages cover the run in order."""

import subprocess
import sys

from paths import REPO
from wm_core import contract
from wm_core.cli import build_parser


def test_a_request_is_a_command_line_the_cli_parses_back():
    request = contract.Request(["a.png", "b.png"], "out", model="m", offline=True, device="cpu", dtype="fp32",
                               max_views=8, cameras="cameras.json", pose_output="prior", use_poses=False,
                               depth_dir="depth", depth_scale=0.0005, frames=range(3, 30, 2), gaussians=False,
                               formats=[], extra=["--size", "140"])
    args = build_parser().parse_args(request.arguments())
    assert [str(p) for p in args.input] == ["a.png", "b.png"] and str(args.out) == "out" and args.model == "m"
    assert args.offline and args.dtype == "fp32" and args.max_views == 8 and str(args.cameras) == "cameras.json"
    assert args.pose_output == "prior" and args.no_poses and not args.no_intrinsics
    assert str(args.depth_dir) == "depth" and args.depth_scale == 0.0005 and args.frames == range(3, 30, 2)
    assert args.no_gaussians and args.formats == [] and args.size == 140
    defaults = build_parser().parse_args(contract.Request(["x"], "o").arguments())
    assert defaults.model is None and not defaults.offline and defaults.formats == list(build_parser().parse_args(
        ["x", "--out", "o"]).formats)


def test_stages_cover_the_run_in_order():
    spans = list(contract.STAGES.values())
    assert spans[0][0] == 0.0 and spans[-1][1] == 1.0
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    done = [contract.overall_progress(stage, f) for stage in contract.STAGES for f in (0, 0.5, 1)]
    assert done == sorted(done) and contract.overall_progress("unknown", 0.5) == 0.0


def test_events_are_json_objects_per_line():
    assert contract.parse_event('{"stage": "heads", "fraction": 0.5}') == {"stage": "heads", "fraction": 0.5}
    assert contract.parse_event("a library's stray print") is None and contract.parse_event("[1, 2]") is None


def test_the_contract_imports_without_numpy_or_torch():
    code = "import sys; import wm_core.contract; assert not {'numpy', 'torch'} & set(sys.modules), sys.modules"
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
