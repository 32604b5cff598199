"""The compiled virtual-time kernel: one loop over both endpoints and both directions, calling the
cores' own compiled functions (docs/design.md, "One implementation").

Every behaviour it runs is the cores': the regulator's store and play, the receive rules
(`admit`), the state machines, each scheme's `control`, the slave's tick, netem's `submit` and
`release_due`, the adaptive regulator's leader and follower. What is written here is only the
order the virtual-time driver (telemu/virtual_driver.py) calls them in, with the state in records
and arrays instead of objects. tests/test_compiled.py and scripts/goldens.py hold its run
directories to the cores' byte for byte for every configuration it accepts;
telemu/compiled_driver.py says which those are, prepares the records and turns the results back
into the cores' records.

What virtual time lets it skip: one session per sender and no key, so the session rules reduce
to freshness before the first datagram; datagrams are never encoded, since a receiver can read a
sender's samples and schedule block from its history, and a corrupted datagram's rejection is
looked up in a table the real codec made (telemu/compiled_driver.py's `corruption_table`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from telemu.common.adaptive import block_valid, follower_report, take_block
from telemu.common.codec import CRC_BYTES, HEADER_BYTES, MAX_SAMPLES, SCHEDULE_BYTES
from telemu.common.endpoint import DUP, IMPLAUSIBLE, admit
from telemu.common.jit import inline, jit
from telemu.common.regulator import note_row
from telemu.master.adaptive import leader_before_tick
from telemu.master.compiled import master_tick
from telemu.netem.link_path import COPY_BIT, COPY_SEQ, release_due, submit
from telemu.slave.compiled import slave_tick

SENDER = 0
"""The sender's session as the receivers' rules see it: in virtual time there is one per side."""
UNTAGGED_BYTES = HEADER_BYTES + CRC_BYTES
"""A datagram's size without its samples (no key, no schedule block: docs/protocol.md)."""

class Rules(NamedTuple):
    """The receivers' and netem's numbers for a run."""

    fresh_ns: int
    """How old a datagram may be when it arrives (common/endpoint.py)."""
    watchdog_slave: int
    """Ticks of missing samples after which the slave holds."""
    watchdog_master: int
    """...and the master is DEGRADED."""
    max_in_flight: int
    """Copies a direction may hold queued (netem/link.py)."""


class Output(NamedTuple):
    """What a run fills in: every row's floats and ints (records, a tick each), every arrival,
    each receiver's datagrams by status, and how many arrivals each receiver logged."""

    master_f: np.ndarray
    """MASTER_FLOATS (master/compiled.py)."""
    master_i: np.ndarray
    """ROW_INTS (common/compiled_batch.py)."""
    slave_f: np.ndarray
    """SLAVE_FLOATS (slave/compiled.py)."""
    slave_i: np.ndarray
    arrivals_slave: np.ndarray
    arrivals_master: np.ndarray
    statuses: np.ndarray
    arrivals_logged: np.ndarray
    """[the slave's, the master's]."""


# --- a receiver (common/endpoint.py) ---------------------------------------------------------

@inline
def receive(rx, session, history, limits, seq, now, T_ns, fresh_ns, tick):
    """Inbox.receive of a genuine datagram of `seq` into the RegulatorState rx before receiver tick
    `tick`, by the Inbox's own rules (common/endpoint.py); virtual time: one sender session, no key,
    the samples read from the sender's history."""
    return admit(session, rx, history[seq::-1][:min(seq + 1, MAX_SAMPLES)], limits, SENDER, seq, seq * T_ns, now,
                 fresh_ns, 0, tick)


# --- the whole run ---------------------------------------------------------------------------

@jit
def run(n_ticks, T, T_ns, reference, m2s, s2m, rng_m2s, rng_s2m, reg, rx_slave, rx_master, session_slave,
        session_master, ctl, sl, master, slave, corruption, sched, out):
    """Both endpoints and both directions for n_ticks; every record into the arrays of `out`.

    `m2s` and `s2m` are the directions' LinkRecords (netem/link_path.py), whose fates hold the
    run's; `reg` the Rules; `rx_slave` and `rx_master` the
    receivers' RegulatorStates (common/regulator.py) and `session_slave`, `session_master` their
    SessionStates (common/endpoint.py), left as the run ends them;
    `ctl` = the master's controller (kind, PID, gains, ZOH, L_rt, smo offset, limit);
    `sl` = the slave (nominal ZOH, MTC, actual arm, load, limits); `master` and `slave` their
    states at tick 0 (master/compiled.py, slave/compiled.py), left as the run ends them; `sched` the
    Schedule; `out` the Output.
    """
    fresh_ns, wd_c, wd_f, max_in_flight = reg
    sessions = (session_slave, session_master)
    master_f, master_i, slave_f, slave_i = out.master_f, out.master_i, out.slave_f, out.slave_i
    arrivals_slave, arrivals_master, statuses, n_arrivals = (out.arrivals_slave, out.arrivals_master, out.statuses,
                                                             out.arrivals_logged)
    links = (m2s, s2m)
    # histories: what each sender sent, by seq (the master's u; the slave's feedback sample)
    u_history = np.zeros((n_ticks, 1))
    fb_history = np.zeros((n_ticks, 2))
    limits_c = sl.limits
    limits_f = ctl.limits
    block_bytes = SCHEDULE_BYTES if sched.on else 0
    blocks = (sched.control_blocks, sched.feedback_blocks)  # what the slave receives, then the master
    for k in range(n_ticks):
        now = k * T_ns
        # netem releases what is due into the receivers: master_to_slave first, as NetemPair does.
        for direction in range(2):
            link = links[direction]
            if link.scalars[0].queued == 0 or link.heap[0, 0] > now:
                continue
            m = release_due(link, now)
            r = direction  # 0: the slave receives, 1: the master
            rx, arrivals = (rx_slave, arrivals_slave) if r == 0 else (rx_master, arrivals_master)
            history, limits = (u_history, limits_c) if r == 0 else (fb_history, limits_f)
            sender_session = ctl.session if r == 0 else sl.session
            for j in range(m):
                slot = link.due[j]
                seq, bit = link.copies[slot, COPY_SEQ], link.copies[slot, COPY_BIT]
                a = n_arrivals[r]
                n_arrivals[r] = a + 1
                arrivals[a, 0] = k
                if bit >= 0:
                    reason, logged_seq = corruption_of(corruption, r, min(seq + 1, 32), bit, seq)
                    arrivals[a, 1], arrivals[a, 2], arrivals[a, 3], arrivals[a, 4] = logged_seq, -1, reason, 0
                    statuses[r, reason] += 1
                    continue
                block = blocks[r][seq] if sched.on else blocks[r][0]
                if sched.on and not block_valid(sched, r == 0, block[0], block[1], block[2], k):
                    status = IMPLAUSIBLE
                else:
                    status = receive(rx, sessions[r], history, limits, seq, now, T_ns, fresh_ns, k)
                    if sched.on and status <= DUP:
                        take_block(sched, r == 0, block[0], block[1], block[2], rx)
                statuses[r, status] += 1
                delay = now - seq * T_ns if status <= DUP else 0
                arrivals[a, 1], arrivals[a, 2], arrivals[a, 3], arrivals[a, 4] = seq, sender_session, status, delay

        # the slave's tick (slave/core.py), then the master's (master/core.py)
        played = slave_tick(k, T, sl, slave, rx_slave, wd_c, slave_f[k], fb_history[k])
        note_row(slave_i[k], slave.machine[0].state, played, rx_slave)
        if sched.on:
            b = sched.feedback_blocks[k]
            b[0], b[1], b[2] = follower_report(sched.numbers, sched.follower, rx_slave, k)
        submit(rng_s2m, s2m, k, 0, UNTAGGED_BYTES + block_bytes + 16 * min(k + 1, MAX_SAMPLES), now, max_in_flight)
        if sched.on:
            leader_before_tick(sched.numbers, sched.leader, sched.decisions, rx_master, sched.delayed, k)
            m = sched.leader[0]
            b = sched.control_blocks[k]
            b[0], b[1], b[2] = m.announced_at, m.announced_control, m.announced_feedback
        played, u = master_tick(k, T, ctl, master, rx_master, wd_f, reference[k], master_f[k], sched.delayed,
                                sched.on and sched.predicts)
        u_history[k, 0] = u
        note_row(master_i[k], master.machine[0].state, played, rx_master)
        submit(rng_m2s, m2s, k, 0, UNTAGGED_BYTES + block_bytes + 8 * min(k + 1, MAX_SAMPLES), now, max_in_flight)



@inline
def corruption_of(table, receiver, count, bit, seq):
    """The codec's reason for a datagram with one bit flipped, and the seq its header then shows.
    table[r, count, bit] covers the first four bytes (version, kind, flags, count); a flip past
    them fails the CRC, whose code is table[r, 0, 0]. A flip in the top bit of seq shows as a
    negative int64 here (telemu/compiled_driver.py reads it back unsigned)."""
    reason = table[receiver, count, bit] if bit < 32 else table[receiver, 0, 0]
    logged = seq
    if 64 <= bit < 128:
        logged = seq ^ (np.int64(1) << (bit - 64))
    return reason, logged
