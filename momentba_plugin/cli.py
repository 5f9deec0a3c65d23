"""`momentba` command line. Each subcommand lives in `momentba_plugin.commands.<name>` with
`add_arguments(parser)` and `run(args) -> int`; this module only dispatches, so `--help` stays
fast (heavy imports happen inside `run`)."""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from momentba_plugin.errors import MomentBAError

#: (name, one-line help). The module `momentba_plugin.commands.<name>` implements it.
COMMANDS = [
    ("demo", "synthetic sequence, constant/isotropic/anisotropic covariance, RPE table"),
    ("info", "frames, resolution, camera and ground truth of a sequence"),
    ("synth", "render a synthetic sequence with ground truth to a folder"),
    ("run", "run the monocular VO on a sequence, writing trajectory.txt incrementally"),
    ("rpe", "relative pose error (and ATE) between two trajectory files, evo-compatible"),
    ("eval", "run an experiment config and print the RPE tables"),
    ("covstats", "covariance statistics (trace, anisotropy, entropy) per texture class"),
    ("viz", "figures: `viz covariances SEQUENCE --frame K` draws the covariance ellipses on a frame"),
    ("calibrate", "fit the softmax temperature tau on sequences with ground truth"),
    ("train", "train the learned tracker (descriptors, BA fine-tuning)"),
]


def _module(name: str):
    return importlib.import_module(f"momentba_plugin.commands.{name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="momentba",
        description="MomentBA: anisotropic correspondence covariances and bundle adjustment for monocular VO.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--quiet", action="store_true", help="no progress bars, warnings only")
        _module(name).add_arguments(p)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    level = logging.DEBUG if args.verbose else (logging.WARNING if getattr(args, "quiet", False) else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(_module(args.command).run(args) or 0)
    except MomentBAError as exc:
        print(f"momentba {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"momentba {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
