"""Command line: ``python -m wm_core <command> ...`` or ``worldmirror <command> ...`` (``reconstruct``,
``serve``, ``download``, ``train``, ``eval``, ``eval-solve``, ``bench``). The Blender extension ships only the first
three."""

import importlib.util
import sys

COMMANDS = {"reconstruct": "wm_core.cli", "serve": "wm_core.serve", "download": "wm_core.weights",
            "train": "wm_core.training.train", "eval": "wm_core.evaluation.evaluate",
            "eval-solve": "wm_core.evaluation.camera_solve", "bench": "wm_core.bench"}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(f"usage: python -m wm_core {{{','.join(COMMANDS)}}} ...", file=sys.stderr if argv and argv[0] not in
              ("-h", "--help") else sys.stdout)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module = COMMANDS[argv[0]]
    if importlib.util.find_spec(module.rpartition(".")[0] if module.count(".") > 1 else module) is None:
        print(f"error: '{argv[0]}' is not part of this installation (the Blender extension ships reconstruct, "
              "serve and download only); use a checkout or 'pip install .'", file=sys.stderr)
        return 2
    return importlib.import_module(module).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
