"""`python -m netem`: the impairment proxy process (SPEC §8)."""

import sys

from netem.shell import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
