"""summary.json, built in one place from what the cores report (their `stats()`).

Both drivers end with the same three dicts: the master's and the slave's
`stats()` (in real time read back from <name>_stats.json) and netem's
per-direction counts (`NetemPair.stats()`; none in a replay). The
trajectory metrics come from the per-tick columns (telemu/metrics.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from telemu.common.directions import DIRECTIONS, RECEIVER, SENDER
from telemu.config import Config
from telemu.metrics import control_delays, trajectory_metrics

REGULATOR_COUNTS = ("underruns", "late", "rescued", "stale", "played", "max_occupancy")


def direction_counts(sender: Mapping[str, Any], receiver: Mapping[str, Any],
                     link: Mapping[str, Any] | None) -> dict[str, Any]:
    """One direction's network and regulator counts, as summary.json has them.

    `received` counts only what the receiver accepted from its peer's session
    (docs/recording.md); whatever it refused, forged or stale, is under
    `rejected`, by reason.
    """
    regulator = receiver.get("regulator", {})
    out: dict[str, Any] = {
        "sent": sender.get("sent", 0),
        "received": receiver.get("received", 0),
        "duplicates": receiver.get("duplicates", 0),
        **{key: regulator.get(key, 0) for key in REGULATOR_COUNTS},
        "rejected": dict(receiver.get("rejected", {})),
    }
    if link is not None:
        out.update(lost=link["lost"], reordered=link["reordered"], delivered=link["delivered"],
                   duplicated=link["duplicated"], corrupted=link["corrupted"], dropped=link["dropped"],
                   delay_ms={"min": link["min_delay_ms"], "mean": link["mean_delay_ms"],
                             "max": link["max_delay_ms"]})
    else:
        out["lost"] = max(0, out["sent"] - out["received"])
    return out


ADAPTIVE_KEYS = {"master": ("switch_count", "delay_ticks", "switches", "decided_switches", "late_switches",
                            "held_for_switch", "skipped_for_switch"),
                 "slave": ("switch_count", "delay_ticks", "switches", "held_for_switch", "skipped_for_switch")}


def adaptive_record(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, Any] | None:
    """The adaptive regulator's switches, as each side took them (docs/adaptive.md); None in fixed mode."""
    if "switches" not in stats.get("slave", {}):
        return None
    return {side: {key: stats[side][key] for key in keys if key in stats.get(side, {})}
            for side, keys in ADAPTIVE_KEYS.items()}


def summarize(config: Config, master: Mapping[str, Any], slave: Mapping[str, Any],
              stats: Mapping[str, Mapping[str, Any]], links: Mapping[str, Mapping[str, Any]] | None,
              ticks: int, ideal: Any = None) -> dict[str, Any]:
    """The whole summary: metrics from the columns, counts from the stats, what ran.
    `ideal` is theta_ideal when the caller has it already (the compiled engine)."""
    switches = adaptive_record(stats)
    summary = trajectory_metrics(config, master, slave, ideal, control_delays(config, switches, ticks))
    if switches is not None:
        summary["adaptive"] = switches
    summary["directions"] = {
        d: direction_counts(stats.get(SENDER[d], {}), stats.get(RECEIVER[d], {}),
                            links.get(d) if links is not None else None)
        for d in DIRECTIONS
    }
    summary["configuration"] = config.master.configuration
    summary["ticks"] = ticks
    summary["duration_s"] = ticks * config.T
    summary["settle_s"] = config.run.settle_s
    return summary
