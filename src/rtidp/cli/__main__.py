"""`python -m rtidp.cli`: the `rtidp` command."""

import sys

from rtidp.cli import main

sys.exit(main())
