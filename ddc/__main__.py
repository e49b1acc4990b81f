"""``python -m ddc`` is the ``ddc`` command."""
import sys

from . import main

sys.exit(main())
