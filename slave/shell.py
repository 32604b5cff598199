"""The slave process, `python -m telemu.slave` or `telemu slave` (docs/realtime.md).

The shared real-time driver (common/realtime_driver.py) runs the slave core.
Its telemetry goes out on the ticks k that are L_c after the master's, so
the launcher can set the slave's theta_act(k) beside the master's
theta_ideal(k - L_c) and r(k - L_c).
"""

from __future__ import annotations

from typing import Any

from telemu.common.compiled_side import unsupported
from telemu.common.realtime_driver import endpoint_arguments, launch_endpoint
from telemu.slave.config import setup_from_table
from telemu.slave.core import SlaveCore

DESCRIPTION = "The slave: the regulated u, the slave model, the MTC and the arm, ticking in real time."


def main(argv: list[str] | None = None, prog: str = "python -m telemu.slave") -> int:
    args = endpoint_arguments(prog, DESCRIPTION).parse_args(argv)

    setups = []

    def make_core(table: dict[str, Any], session: int, key: bytes | None):
        setups.append(setup_from_table(table))
        return SlaveCore(setups[0], session, key), setups[0].timing

    def make_fast(core: Any, key: bytes | None, io: dict[str, Any]):
        why = unsupported(key, io["sock"])
        if why is not None:
            return why
        from telemu.slave.compiled_loop import compiled_slave  # numba loads only when it may run

        return compiled_slave(core, setups[0], key, **io)

    return launch_endpoint("slave", prog, args, make_core, telemetry_phase=lambda side: side.delay_ticks,
                           make_fast=make_fast)
