"""`python -m telemu.slave` (or `telemu slave`): the slave process (docs/realtime.md)."""

import sys

if __spec__ is not None and not __spec__.name.startswith("telemu."):  # `python -m slave` in a checkout
    print("python -m slave is now: python -m telemu.slave (or: telemu slave)", file=sys.stderr)
    sys.exit(2)

from telemu.slave.shell import main

sys.exit(main(sys.argv[1:]))
