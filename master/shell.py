"""The master process, `python -m telemu.master` or `telemu master` (docs/realtime.md).

The shared real-time driver (common/realtime_driver.py) runs the master core;
this shell adds the operator port, where the launcher's keyboard sends
commands (master/operator.py). Only the configured --operator-peer is heard
there, and with a key only sealed, fresh commands count.
"""

from __future__ import annotations

import socket
from typing import Any

from telemu.common.compiled_side import unsupported
from telemu.common.process import Address, DatagramReader, parse_address, parse_bind, resolve, udp_socket
from telemu.common.realtime_driver import endpoint_arguments, launch_endpoint
from telemu.master.config import setup_from_table
from telemu.master.core import MasterCore
from telemu.master.operator import HOLD, INVALID, OperatorCommands

DESCRIPTION = "The master: the operator's reference, controller C and its predictor, ticking in real time."


class OperatorPort:
    """The operator commands waiting on the --operator socket, applied to the core before a tick."""

    def __init__(self, sock: socket.socket, peer: Address, commands: OperatorCommands, core: MasterCore):
        self.sock = sock
        self.peer = peer
        self.commands = commands
        self.core = core
        self.counts = {"foreign": 0, "recv_errors": 0}
        self._reader = DatagramReader(sock, peer, self.counts)

    def poll(self) -> None:
        for data in self._reader.read():
            command = self.commands.decode(data)
            if command is INVALID:
                continue
            if command == HOLD:
                self.core.hold_operator_reference()
            else:
                self.core.set_operator_reference(command)

    def stats(self) -> dict[str, int]:
        return {"operator_commands": self.commands.accepted, "operator_rejected": self.commands.rejected,
                "operator_foreign": self.counts["foreign"]}


def main(argv: list[str] | None = None, prog: str = "python -m telemu.master") -> int:
    parser = endpoint_arguments(prog, DESCRIPTION)
    parser.add_argument("--operator", type=parse_bind, default=None, metavar="HOST:PORT",
                        help="a local UDP address for operator commands (telemu run's keyboard), "
                             "or fd:N")
    parser.add_argument("--operator-peer", type=parse_address, default=None, metavar="HOST:PORT",
                        help="the only address operator commands are accepted from "
                             "(needed with --operator)")
    args = parser.parse_args(argv)
    if (args.operator is None) != (args.operator_peer is None):
        parser.error("--operator and --operator-peer go together")

    setups = []

    def make_core(table: dict[str, Any], session: int, key: bytes | None):
        setups.append(setup_from_table(table))
        core = MasterCore(setups[0], session, key)
        core.track_ideal()  # the dashboard's live transparency error
        return core, setups[0].timing

    def make_fast(core: Any, key: bytes | None, io: dict[str, Any]):
        why = unsupported(key, io["sock"])
        if why is not None:
            return why
        from telemu.master.compiled_loop import compiled_master  # numba loads only when it may run

        return compiled_master(core, setups[0], key, **io)

    def make_side(core: Any, local_key: bytes | None) -> list:
        if args.operator is None:
            return []
        return [OperatorPort(udp_socket(args.operator, "--operator"),
                             resolve(args.operator_peer, "--operator-peer"),
                             OperatorCommands(local_key), core)]

    return launch_endpoint("master", prog, args, make_core, make_side, make_fast=make_fast)
