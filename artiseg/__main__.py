"""``python -m artiseg``: the same as the ``artiseg`` command."""

import sys

from .cli import main

sys.exit(main())
