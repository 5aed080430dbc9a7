"""``python -m findernet.cli``: the same entry point as the ``findernet`` command (e.g. under torchrun)."""

import sys

from findernet.cli import main

sys.exit(main())
