"""The slave process, `python -m slave` or `telemu slave` (docs/realtime.md).

The shared real-time driver (common/realtime_driver.py) runs the slave core.
Its telemetry goes out on the ticks k that are L_c after the master's, so
the launcher can set the slave's theta_act(k) beside the master's
theta_ideal(k - L_c) and r(k - L_c).
"""

from __future__ import annotations

from typing import Any

from common.realtime_driver import endpoint_arguments, launch_endpoint
from slave.config import setup_from_table
from slave.core import SlaveCore

DESCRIPTION = "The slave: the regulated u, the slave model, the MTC and the arm, ticking in real time."


def main(argv: list[str] | None = None, prog: str = "python -m slave") -> int:
    args = endpoint_arguments(prog, DESCRIPTION).parse_args(argv)

    def make_core(table: dict[str, Any], session: int, key: bytes | None):
        setup = setup_from_table(table)
        return SlaveCore(setup, session, key), setup.timing

    return launch_endpoint(prog, args, make_core,
                           telemetry_phase=lambda core: core.regulator.delay_ticks)
