"""``python -m prismdepth``: the same as the ``prismdepth`` command."""

import sys

from .cli import main

sys.exit(main())
