"""`python -m master`: the master process (docs/realtime.md)."""

import sys

from master.shell import main

sys.exit(main(sys.argv[1:]))
