"""``python -m probcal``: the ``probcal`` command."""
import sys

from probcal.cli import main

sys.exit(main())
