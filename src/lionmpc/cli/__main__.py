"""``python -m lionmpc.cli``: the ``lionmpc`` command."""

import sys

from lionmpc.cli import main

sys.exit(main())
