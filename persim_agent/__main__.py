"""``python -m persim_agent``: the ``persim`` command."""

import sys

from persim_cli import main

sys.exit(main())
