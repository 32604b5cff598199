"""The compiled real-time loops, loaded before `telemu run` picks its epoch (docs/realtime.md).

Master, slave and netem each load their compiled loop from numba's cache
before the epoch (master/compiled_loop.py, slave/compiled_loop.py,
netem/compiled_loop.py), and warm up their Python loop, whose cores call
compiled functions too. The first time on a machine numba compiles them;
the launcher does that first, once, and says so, so that its three
processes then load them from the cache instead of compiling them three
times over on the same cores.
"""

from __future__ import annotations

import hashlib
import socket
import sys
from contextlib import ExitStack
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from rich.console import Console

from telemu.common.recording import write_atomic
from telemu.config import Config

COMPILING = ("compiling the real-time loops for this machine, once (up to a minute on 2 cores; later runs load them "
             "from numba's cache)")


def prepare(config: Config, keyed: bool, spinner: bool = False) -> str | None:
    """Load (or compile) the loops `config` will run; None if master and slave will run theirs,
    else why the Python loop will. If numba compiles, it says so once on stderr (and, with
    `spinner`, shows a spinner on the terminal until done)."""
    from telemu.common.compiled_side import unsupported

    if config.run.loop == "python":
        return 'run.loop = "python"'
    why = unsupported(None)  # numba, and little-endian Linux
    if why is not None:
        return why
    from telemu.common.realtime_driver import warm_up_core
    from telemu.compiled_driver import compile_notice
    from telemu.master.compiled_loop import compiled_master
    from telemu.master.core import MasterCore
    from telemu.netem.compiled_loop import compiled_netem
    from telemu.netem.pair import NetemPair
    from telemu.netem.shell import warm_up as warm_up_netem
    from telemu.slave.compiled_loop import compiled_slave
    from telemu.slave.core import SlaveCore

    endpoints = unsupported(b"key" if keyed else None)  # netem runs compiled keyed too
    marker = _marker(config, keyed)
    if marker.is_file():  # loaded and warmed once since this code was installed: in the cache
        return marker.read_text() or None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        peer = ("127.0.0.1", 9)
        io = {"sock": sock, "peer": peer, "side": None, "clock": "monotonic", "t0": 0,
              "period_ns": config.timing.T_ns}
        wires = SimpleNamespace(master_side=sock, slave_side=sock, master=peer, slave=peer, control=sock)
        loops: list[Any] = [compiled_netem(NetemPair(config.netem_setup), wires, "monotonic", 0)]
        if endpoints is None:
            loops += [compiled_master(MasterCore(config.master_setup, 0), config.master_setup, None, **io),
                      compiled_slave(SlaveCore(config.slave_setup, 0), config.slave_setup, None, **io)]
        with ExitStack() as stack:
            def say(text: str) -> None:
                print(f"telemu: {text}", file=sys.stderr, flush=True)
                if spinner:
                    stack.enter_context(Console(stderr=True).status("compiling the real-time loops"))

            stack.enter_context(compile_notice(say, COMPILING))
            for loop in loops:
                if not isinstance(loop, str):
                    loop.prepare()
            warm_up_netem()
            for core in (MasterCore(config.master_setup, 0), SlaveCore(config.slave_setup, 0)):
                warm_up_core(core, config.timing.T_ns)
    why_python = endpoints or "; ".join(loop for loop in loops[1:] if isinstance(loop, str)) or None
    try:
        write_atomic(marker, (why_python or "").encode())
    except OSError:  # an unwritable cache: the next run loads them again here, as this one did
        pass
    return why_python


def _marker(config: Config, keyed: bool) -> Path:
    """The file that says the loops of this kind of run are in numba's cache, with their warm-ups:
    once there, `prepare` has nothing to do (the processes load them in their own time before the
    epoch), and `telemu run` starts sooner. The cache directory is named by a digest of
    telemu's code (common/jit.py), so any change to the code starts without markers."""
    import numba

    from telemu.common import jit

    arm = "-mujoco" if config.slave.mujoco else ""  # its slave loads no compiled loop: not one for the rest
    kind = f"{'keyed' if keyed else 'open'}-{config.regulator.mode}-{config.master.configuration}{arm}"
    # The same code installed elsewhere shares the loops (common/jit.py's PackageLocator); the
    # install's path is in the name still, so that each install warms its own Python loop once.
    where = hashlib.sha256(str(Path(__file__).resolve().parent).encode()).hexdigest()[:12]
    return jit.cache_dir() / f"prepared-{kind}-{where}-numba{numba.__version__}"
