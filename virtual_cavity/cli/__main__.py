"""``python -m virtual_cavity.cli``: the same as ``vcav``."""
import sys

from virtual_cavity.cli import main

sys.exit(main())
