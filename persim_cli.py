"""The ``persim`` command's launcher: a module outside the packages, so that Ctrl-C or SIGTERM while
torch, Gymnasium and MuJoCo load (seconds) ends in one line and exit 130, as it does later."""

import signal
import sys


def main() -> int:
    """Run :func:`persim_agent.cli.main`; a Ctrl-C it did not handle (imports) is one line, 130.
    Once the command is over, SIGINT and SIGTERM are ignored: the interpreter's teardown (most of
    a second of torch's finalisers) would otherwise end in a traceback or a silent death.
    SIGTERM during the imports ends as Ctrl-C does (the command installs the same rule for its
    own run)."""
    signal.signal(signal.SIGTERM, _terminated)
    try:
        from persim_agent.cli import main as persim
        return persim()
    except KeyboardInterrupt:
        print("persim: interrupted", file=sys.stderr)
        return 130
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


def _terminated(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
