"""The numbers the compiled engines give what the cores name: arrival statuses, states, columns.

Plain constants, without numba: the virtual-time driver (telemu/compiled_driver.py)
and the real-time driver (common/realtime_driver.py) read them to turn arrays
back into the cores' records.
"""

from __future__ import annotations

from telemu.common.endpoint import STATUSES  # noqa: F401  (the drivers read it from here)
from telemu.common.states import STATES as STATE_ENUMS

STATES = tuple(s.value for s in STATE_ENUMS)
"""common/states.py's State values, by their codes (the index: RUNNING, DEGRADED, SAFE_HOLD)."""
