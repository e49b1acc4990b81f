"""``python -m controller``: see :mod:`controller.cli`."""
import sys

from controller.cli import main

sys.exit(main())
