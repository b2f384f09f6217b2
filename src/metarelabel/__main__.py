"""``python -m metarelabel``: the command line (``metarelabel.cli``)."""

import sys

from metarelabel.cli import main

sys.exit(main())
