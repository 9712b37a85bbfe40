"""``python -m tracker_homing.cli``: the same as the ``tracker-homing`` command."""

import sys

from .main import main

sys.exit(main())
