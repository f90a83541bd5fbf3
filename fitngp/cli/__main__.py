"""``python -m fitngp.cli``: the ``fitngp`` command."""

import sys

from fitngp.cli import main

sys.exit(main())
