"""The ``ilctrack`` program (also ``python -m ilctrack``).

Loading the CLI imports numpy, scipy and cvxpy, about half a second. A Ctrl-C in that
time would print a KeyboardInterrupt traceback from deep inside them; nothing has been
written yet, so it gets the same one line and exit code as a Ctrl-C during a run.
"""

from __future__ import annotations

import sys

from ilctrack.cli.codes import INTERRUPTED, INTERRUPTED_MESSAGE


def main() -> None:
    """The program. ``learn step`` goes first to the session's step server (``learn serve``)
    when one serves it, before anything beyond the standard library is imported."""
    if sys.argv[1:3] == ["learn", "step"]:
        try:
            from ilctrack.sessions.served import step_if_served

            code = step_if_served(sys.argv[1:])
        except KeyboardInterrupt:  # before the step was sent: nothing was run
            sys.stderr.write(INTERRUPTED_MESSAGE + "\n")
            raise SystemExit(INTERRUPTED) from None
        if code is not None:
            raise SystemExit(code)
    cold_main()


def cold_main() -> None:
    """The program run in this process."""
    try:
        import ilctrack.cli

        ilctrack.cli.LEARN_ONLY = sys.argv[1:2] == ["learn"]  # the other commands: not needed
        from ilctrack.cli.app import program
    except KeyboardInterrupt:
        sys.stderr.write(INTERRUPTED_MESSAGE + "\n")
        raise SystemExit(INTERRUPTED) from None
    program()


if __name__ == "__main__":
    main()
