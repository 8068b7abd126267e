"""``python -m shadowcarve.cli``."""
import sys

from . import main

sys.exit(main())
