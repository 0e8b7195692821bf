"""The ``persim`` command's launcher: a module outside the packages, so that Ctrl-C while torch,
Gymnasium and MuJoCo load (seconds) ends in one line and exit 130, as it does later."""

import signal
import sys


def main() -> int:
    """Run :func:`persim_agent.cli.main`; a Ctrl-C it did not handle (imports) is one line, 130.
    Once the command is over, SIGINT and SIGTERM are ignored: the interpreter's teardown (most of
    a second of torch's finalisers) would otherwise end in a traceback or a silent death."""
    try:
        from persim_agent.cli import main as persim
        return persim()
    except KeyboardInterrupt:
        print("persim: interrupted", file=sys.stderr)
        return 130
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
