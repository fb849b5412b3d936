"""``python -m study.sweep run|show ...``."""

import sys

from study.sweep.cli import main

sys.exit(main())
