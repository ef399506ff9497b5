"""``python -m ggsd``: the command-line interface."""

import sys

from ggsd.cli import main

sys.exit(main())
