"""``python -m cablepose``: the command line (as the ``cablepose`` console script)."""

from cablepose.cli import console_main

console_main()
