"""``python -m casadical.cli``."""

import sys

from casadical.cli import main

sys.exit(main())
