"""``python -m viscut``: the ``viscut`` command."""

import sys

from viscut.cli import main

sys.exit(main())
