"""The operator at the dashboard's keyboard (docs/realtime.md): keys in, operator commands out."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import sys
import termios
import time
import tty
from collections.abc import Callable

from telemu.dashboard import Board
from telemu.device_input import DeviceInput
from telemu.master import operator


class Keyboard:
    """The operator at the dashboard: k takes r over from the preset's reference
    where it is, or hands it back; up/down or +/- move it by STEP_RAD; q ends the run.

    Commands go to the master's --operator socket (master/operator.py): "hold" (take over
    at the master's current r), a value in rad, or None (hand back), each with a growing
    counter and sealed when keyed. The value the master holds comes back in its telemetry,
    and every step is taken from that, so the command can be repeated a few times a second
    and a lost datagram heals."""

    STEP_RAD = 0.1

    def __init__(self, board: Board, sock: socket.socket, master_operator: tuple[str, int],
                 stop: Callable[[str], None], key: bytes | None = None, device: DeviceInput | None = None):
        self.board = board
        self.device = device
        """The operator's input device (telemu/device_input.py): it drives r unless k has taken over."""
        self.address = master_operator
        self.stop = stop
        self.key = key
        self.r: float | str | None = None
        """What the master should hold: None, "hold" (until it reports a value), or rad."""
        self._used = device is not None
        self._sent = 0
        self._sock = sock
        self._sock.setblocking(False)

    @contextlib.contextmanager
    def attached(self, loop: asyncio.AbstractEventLoop):
        """Read keys from the terminal (cbreak mode) for the duration of the block."""
        fd = sys.stdin.fileno() if sys.stdin is not None else -1
        if fd < 0 or not os.isatty(fd):
            yield
            return
        saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        loop.add_reader(fd, self._on_input, fd)
        self.board.keys = "k: take r  ↑/↓: ±0.1 rad  q: quit"
        try:
            yield
        finally:
            loop.remove_reader(fd)
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)

    def _on_input(self, fd: int) -> None:
        data = os.read(fd, 64)
        for key in data.replace(b"\x1b[A", b"+").replace(b"\x1b[B", b"-").decode(errors="ignore"):
            self.press(key)

    def press(self, key: str) -> None:
        if key == "q":
            self.stop("keyboard")
        elif key == "k":
            self._used = True
            if self.r is not None and self.device is not None:  # back to the device, from where r is
                held = self._held()
                if isinstance(held, float):
                    self.device.axis.resume(held, time.monotonic())
            self.r = None if self.r is not None else "hold"
        elif key in "+-":
            held = self._held()
            if isinstance(held, float):  # once the master has confirmed taking over
                self.r = held + (self.STEP_RAD if key == "+" else -self.STEP_RAD)
        self.resend()

    def _held(self) -> float | str | None:
        """The value in force: ours once the master has confirmed taking over."""
        if self.r == "hold":
            reported = self.board.processes.get("master", {}).get("operator")
            return reported if isinstance(reported, float) else "hold"
        return self.r

    def resend(self) -> None:
        """Send the current command; repeated a few times a second, so a lost datagram heals."""
        if not self._used:
            return
        self.r = self._held()
        command = self.r
        if command is None and self.device is not None:
            command = self.device.r()
            self.board.source = "device lost, held" if self.device.lost else "device"
        else:
            self.board.source = "preset" if command is None else "keyboard"
        self.board.operator = command if isinstance(command, float) else None
        self._sent += 1
        try:
            self._sock.sendto(operator.encode(self._sent, command, self.key), self.address)
        except OSError:
            pass
