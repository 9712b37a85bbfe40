"""``python -m tracker_homing.cli``: the same as the ``tracker-homing`` command."""

from .main import main

main()
