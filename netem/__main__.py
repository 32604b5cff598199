"""`python -m telemu.netem` (or `telemu netem`): the impairment proxy process (docs/realtime.md, docs/netem.md)."""

import sys

if __spec__ is not None and not __spec__.name.startswith("telemu."):  # `python -m netem` in a checkout
    print("python -m netem is now: python -m telemu.netem (or: telemu netem)", file=sys.stderr)
    sys.exit(2)

from telemu.netem.shell import main

sys.exit(main(sys.argv[1:]))
