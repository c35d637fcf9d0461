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
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError) as err:  # bad input: a clear message, no traceback
        msg = err.args[0] if err.args else str(err)
        print(f"lionmpc {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
