"""lionmpc: NMPC of lithium-ion batteries with physics-based models."""

from __future__ import annotations

import argparse
import sys

#: Exit code of a usage error (bad option, bad value, bad output folder), as argparse.
EXIT_USAGE = 2


def _join_negative_values(argv: list[str]) -> list[str]:
    """``["--current", "-1e6"]`` -> ``["--current=-1e6"]``.

    argparse takes ``-1e6`` (and ``-inf``, ``-nan``) for an option name, so a negative
    number in exponent notation could not be given as a value; joined with ``=`` it is
    always the option's value.
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if (tok.startswith("--") and "=" not in tok and nxt is not None
                and nxt.startswith("-") and _is_number(nxt)):
            out.append(f"{tok}={nxt}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _one_line(err: BaseException) -> str:
    msg = err.args[0] if err.args and isinstance(err.args[0], str) else str(err)
    msg = " ".join(str(msg).split())
    return msg if len(msg) <= 400 else msg[:397] + "..."


def build_parser() -> argparse.ArgumentParser:
    """The ``lionmpc`` argument parser with its subcommands."""
    parser = argparse.ArgumentParser(prog="lionmpc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    from lionmpc.cli import charge, codegen, report, reproduce, simulate, sweep

    charge.add_parser(sub)
    reproduce.add_parser(sub)
    simulate.add_parser(sub)
    report.add_parser(sub)
    codegen.add_parser(sub)
    sweep.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lionmpc`` command; returns the exit code.

    0 success; 1 a run that did not complete (the command says why); 2 a usage error
    or any other lionmpc error, with one line naming the problem (no traceback);
    130 / 143 interrupted by SIGINT / SIGTERM (results so far kept and marked).
    """
    from lionmpc.runtime import RunInterrupted, exit_code_for

    parser = build_parser()
    argv = _join_negative_values(list(sys.argv[1:] if argv is None else argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed its one-line usage error
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    prog = f"lionmpc {args.command}"
    try:
        return int(args.func(args) or 0)
    except RunInterrupted as err:
        print(f"{prog}: {_one_line(err)}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"{prog}: interrupted by SIGINT", file=sys.stderr)
        return exit_code_for("SIGINT")
    except (ValueError, TypeError, KeyError) as err:  # bad input: one line, no traceback
        print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # e.g. the disk filled up while writing results
        print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except Exception as err:
        if not type(err).__module__.startswith("lionmpc"):
            raise  # not one of ours: a bug, shown with its traceback
        print(f"{prog}: error: {type(err).__name__}: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
