"""``python -m artiseg.cli``: the same as the ``artiseg`` command."""

import sys

from . import main

sys.exit(main())
