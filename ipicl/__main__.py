"""``python -m ipicl``: the ``ipicl`` command line (:mod:`ipicl.cli`)."""

import sys

from .cli import main

sys.exit(main())
