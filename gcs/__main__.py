"""``python -m gcs``: the same as the ``gcs`` command."""

import sys

from gcs.cli import main

sys.exit(main())
