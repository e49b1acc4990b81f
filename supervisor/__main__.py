"""``python -m supervisor``: see :mod:`supervisor.cli`."""
import sys

from supervisor.cli import main

sys.exit(main())
