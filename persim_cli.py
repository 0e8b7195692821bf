"""The ``persim`` command's launcher: a module outside the packages, so that Ctrl-C while torch,
Gymnasium and MuJoCo load (seconds) ends in one line and exit 130, as it does later."""

import sys


def main() -> int:
    """Run :func:`persim_agent.cli.main`; a Ctrl-C it did not handle (imports) is one line, 130."""
    try:
        from persim_agent.cli import main as persim
        return persim()
    except KeyboardInterrupt:
        print("persim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
