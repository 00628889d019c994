"""``python -m cablepose``: the command line."""

import sys

from cablepose.cli import main

sys.exit(main())
