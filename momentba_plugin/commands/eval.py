"""`momentba eval`: not built yet (see the open issues); exits non-zero rather than pretend."""
import sys


def add_arguments(parser):
    parser.add_argument("args", nargs="*", help="(not built yet)")


def run(args) -> int:
    print("momentba eval: not built yet", file=sys.stderr)
    return 3
