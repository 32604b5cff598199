"""`python -m master`: the master process (SPEC §9)."""

import sys

from common.shell import endpoint_main
from master.core import COLUMNS, MasterCore

if __name__ == "__main__":
    sys.exit(endpoint_main("master", "The master: operator, controller C and predictor, at 1 kHz.",
                           MasterCore, COLUMNS, ("r", "y_fb", "theta_hat", "u"), sys.argv[1:],
                           operator=True))
