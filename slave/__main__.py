"""`python -m slave`: the slave process (SPEC §9)."""

import sys

from common.shell import endpoint_main
from slave.core import COLUMNS, SlaveCore

if __name__ == "__main__":
    sys.exit(endpoint_main("slave", "The slave: regulated u, slave model, MTC and the arm, at 1 kHz.",
                           SlaveCore, COLUMNS, ("u_slv", "theta_model", "theta_act", "u_aux", "load"),
                           sys.argv[1:]))
