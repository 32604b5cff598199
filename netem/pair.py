"""The netem core: both directions and their routing, sans-I/O (docs/netem.md).

    master --> master_to_slave --> slave
    master <-- slave_to_master <-- slave

A datagram from an endpoint enters the direction it sends on; `release_due`
hands each released datagram to the endpoint it is for. The real-time
shell (netem/shell.py) and the virtual-time driver (telemu/virtual_driver.py)
drive this same object.
"""

from __future__ import annotations

from typing import Any

from telemu.common.directions import DIRECTIONS, MASTER_TO_SLAVE, RECEIVER, SLAVE_TO_MASTER
from telemu.netem.config import LinkConfig, NetemSetup
from telemu.netem.link import Fate, Link

_SENDS_ON = {"master": MASTER_TO_SLAVE, "slave": SLAVE_TO_MASTER}


class NetemPair:
    def __init__(self, setup: NetemSetup):
        self.links = {d: Link(d, setup.links[d], setup.seeds[d]) for d in DIRECTIONS}

    def submit(self, sender: str, datagram: bytes, now_ns: int) -> None:
        """A datagram from "master" or "slave" reaches netem at now_ns."""
        self.links[_SENDS_ON[sender]].submit(datagram, now_ns)

    def next_release_ns(self) -> int | None:
        due = [t for t in (link.next_release_ns() for link in self.links.values()) if t is not None]
        return min(due) if due else None

    def min_delay_ns(self) -> int:
        """The shortest time any packet can spend in netem, over both directions."""
        return min(link.min_delay_ns() for link in self.links.values())

    def release_due(self, now_ns: int) -> list[tuple[str, bytes]]:
        """Every datagram due by now_ns, as (receiver, datagram), in release order per direction."""
        out: list[tuple[str, bytes]] = []
        for d, link in self.links.items():
            due = link.next_release_ns()
            if due is not None and due <= now_ns:
                receiver = RECEIVER[d]
                out.extend((receiver, data) for data in link.release_due(now_ns))
        return out

    def take_fates(self) -> list[Fate]:
        """The fates decided since the last call, direction by direction."""
        out = []
        for link in self.links.values():
            out.extend(link.fates)
            link.fates.clear()
        return out

    def abandon_queued(self) -> None:
        """Record every packet still queued as undelivered (netem is stopping)."""
        for link in self.links.values():
            link.abandon_queued()

    def reconfigure(self, direction: str, config: LinkConfig) -> None:
        self.links[direction].reconfigure(config)

    def stats(self) -> dict[str, Any]:
        """Each direction's seed and counts (telemetry, netem_stats.json, the summary)."""
        return {d: {"seed": link.seed, **link.stats.as_dict()} for d, link in self.links.items()}
