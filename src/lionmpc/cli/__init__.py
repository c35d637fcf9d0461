"""lionmpc: NMPC of lithium-ion batteries with physics-based models."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lionmpc`` command."""
    parser = argparse.ArgumentParser(prog="lionmpc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    from lionmpc.cli import reproduce, simulate

    reproduce.add_parser(sub)
    simulate.add_parser(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
