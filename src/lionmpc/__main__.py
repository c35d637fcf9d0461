"""``python -m lionmpc``: the ``lionmpc`` command."""

import sys

from lionmpc.cli import main

sys.exit(main())
