"""``python -m sitl``: run the emulator (see :mod:`sitl.cli`)."""

import sys

from sitl.cli import main

sys.exit(main())
