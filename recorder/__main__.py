"""``python -m recorder``: see :mod:`recorder.service`."""
import sys

from recorder.service import main

sys.exit(main())
