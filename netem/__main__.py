"""`python -m netem`: the impairment proxy process (docs/realtime.md, docs/netem.md)."""

import sys

from netem.shell import main

sys.exit(main(sys.argv[1:]))
