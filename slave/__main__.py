"""`python -m slave`: the slave process (docs/realtime.md)."""

import sys

from slave.shell import main

sys.exit(main(sys.argv[1:]))
