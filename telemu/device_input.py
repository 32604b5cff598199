"""The operator's input device, read (docs/realtime.md): a Linux evdev node, by the `evdev` package
(the `device` extra). telemu/operator_device.py turns its events into r; the keyboard's link to the
master (telemu/keyboard.py) sends it."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

from telemu.common.process import StartupError
from telemu.operator_device import AXES, EV_ABS, MAX_EVENTS_PER_READ, AxisReference, OperatorDevice


class DeviceInput:
    """An open input device and the r its axis gives; `lost` once it is gone (r then held)."""

    def __init__(self, config: OperatorDevice, say: Callable[[str], None]):
        try:
            import evdev
        except ImportError:
            raise StartupError("operator.device", "needs evdev: pip install 'telemu[device]'") from None
        try:
            self._device = evdev.InputDevice(config.device)
        except OSError as e:
            raise StartupError("operator.device", f"cannot open {config.device}: {e.strerror or e}") from None
        code = AXES[config.axis]
        offered = dict(self._device.capabilities()).get(EV_ABS, [])
        axes = {c if isinstance(c, int) else c[0] for c in offered}
        if code not in axes:
            self._device.close()
            raise StartupError("operator.axis", f"{config.device} ({self._device.name}) has no {config.axis}")
        info = self._device.absinfo(code)
        try:
            self.axis = AxisReference(config, info.min, info.max)
        except ValueError as e:
            self._device.close()
            raise StartupError("operator.axis", str(e)) from None
        self.axis.feed([(EV_ABS, code, info.value)])  # where the stick is now
        self.axis.resume(self.axis.target, time.monotonic())
        self.name = f"{self._device.name} {config.axis}"
        self.lost = False
        self._say = say

    @contextlib.contextmanager
    def attached(self, loop):
        """Read the device's events as they come, for the duration of the block."""
        fd = self._device.fd
        loop.add_reader(fd, self._on_input)
        try:
            yield
        finally:
            if not self.lost:
                loop.remove_reader(fd)
            self._device.close()

    def _on_input(self) -> None:
        events = []
        try:
            for _ in range(MAX_EVENTS_PER_READ):
                event = self._device.read_one()
                if event is None:
                    break
                events.append((event.type, event.code, event.value))
        except OSError as e:  # unplugged (ENODEV) or gone: hold r where it is, and say so
            self._lose(e)
        self.axis.feed(events)

    def _lose(self, error: OSError) -> None:
        import asyncio

        self.lost = True
        asyncio.get_running_loop().remove_reader(self._device.fd)
        self._say(f"the operator's device is gone ({error.strerror or error}): r held at "
                  f"{self.axis.output:+.3f} rad")

    def r(self) -> float:
        """r now: the axis' (rate-limited), or where it was when the device went."""
        return self.axis.output if self.lost else self.axis.r(time.monotonic())
