"""Command line: ``python -m wm_core <command> ...`` (``reconstruct``, ``serve``, ``train``, ``eval``, ``bench``)."""

import sys

COMMANDS = {"reconstruct": "wm_core.cli", "serve": "wm_core.serve", "train": "wm_core.training.train", "eval": "wm_core.evaluation.evaluate", "bench": "wm_core.bench"}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(f"usage: python -m wm_core {{{','.join(COMMANDS)}}} ...", file=sys.stderr if argv and argv[0] not in
              ("-h", "--help") else sys.stdout)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    import importlib

    return importlib.import_module(COMMANDS[argv[0]]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
