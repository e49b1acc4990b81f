"""``python -m recorder``: see :mod:`recorder.cli`."""
import sys

from recorder.cli import main

sys.exit(main())
