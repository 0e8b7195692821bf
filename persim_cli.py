"""The ``persim`` command's launcher: a module outside the packages, so that Ctrl-C or SIGTERM while
torch, Gymnasium and MuJoCo load (seconds) ends in one line and exit 130, as it does later."""

import os
import signal
import sys


def _interrupted_while_loading(signum: int, frame: object) -> None:
    # no exception: raised inside an import, numpy and others turn it into an ImportError with a
    # page of advice; nothing has been written yet, so leaving at once loses nothing
    os.write(2, b"persim: interrupted\n")
    os._exit(130)


# installed as this module loads: the window before it is the interpreter's own start-up
for _sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(_sig, _interrupted_while_loading)


def main() -> int:
    """Run :func:`persim_agent.cli.main`. While it loads, Ctrl-C or SIGTERM is one line and exit
    130 at once; during the command a Ctrl-C it did not handle is the same line and 130. Once the
    command is over, SIGINT and SIGTERM are ignored: the interpreter's teardown (most of a second
    of torch's finalisers) would otherwise end in a traceback or a silent death."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupted_while_loading)
    try:
        os.getcwd()
    except FileNotFoundError:   # torch's libraries would then fail to load, naming themselves
        print("persim: error: the current directory no longer exists; cd to one that does",
              file=sys.stderr)
        return 2
    try:
        from persim_agent.cli import main as persim
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _terminated)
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
