"""`python -m telemu.master` (or `telemu master`): the master process (docs/realtime.md)."""

import sys

if __spec__ is not None and not __spec__.name.startswith("telemu."):  # `python -m master` in a checkout
    print("python -m master is now: python -m telemu.master (or: telemu master)", file=sys.stderr)
    sys.exit(2)

from telemu.master.shell import main

sys.exit(main(sys.argv[1:]))
