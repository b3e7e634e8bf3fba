"""``python -m gsff_plugin`` is the ``gsff`` command."""

import sys

from .cli import main

sys.exit(main())
