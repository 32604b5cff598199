"""`python -m telemu`: the same as the `telemu` command."""

import sys

from telemu.cli import main

sys.exit(main())
