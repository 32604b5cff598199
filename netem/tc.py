"""tc-netem's language for one direction: `parse_line` turns the options of a `tc qdisc … netem`
line into the keys of a [netem.<direction>] table, `format_line` prints them back, and
`show_line` prints them as `tc qdisc show` would (docs/netem.md has the side-by-side table).

    delay 100ms 20ms 25% distribution paretonormal loss 0.3% 25%

Every number, unit and rule is iproute2's (tc/q_netem.c, lib/utils.c, lib/utils_math.c,
tc/tc_util.c): keywords abbreviate as tc's matches() allows (`del` for `delay`); unit suffixes
match without case (strcasecmp: `10MS`, `100Mbit`); numbers are read as C's strtod reads them,
and scaled and truncated in the same double arithmetic; an optional number after a keyword is
taken only if it starts with a digit (q_netem.c's NEXT_IS_NUMBER), a signed one also with `-`;
counts take C's bases (`0x10`, `010`); sizes take get_size's suffixes. A bare time is tc's
rule of the iproute2 version given (`TC_VERSIONS`): microseconds for `delay` and `jitter` up to
6.8, nanoseconds from 6.9; nanoseconds for `slot` in both. What tc refuses is refused with tc's
reason, and a keyword that cannot apply to a datagram proxy with the reason why. Unlike tc, a
keyword given twice is refused (tc would keep the last), as are hex and infinite numbers.
A line is split as a shell would split it (quotes, a trailing `# comment`), since that is how
tc receives it.
"""

from __future__ import annotations

import re
import shlex
from decimal import Decimal
from typing import Any

from telemu.common.schema import ConfigError

TC_DEFAULT_LIMIT = 1000
"""tc-netem's default queue limit, in packets (also telemu's queue_limit default)."""
MAX_LINE = 4096
DEFAULT_TC_VERSION = "6.9"
"""The iproute2 whose rules a line is read by unless `tc_version` says otherwise (`tc_rule`)."""
GET_TIME = {"s": 10**6, "sec": 10**6, "secs": 10**6, "ms": 1000, "msec": 1000, "msecs": 1000,
            "us": 1, "usec": 1, "usecs": 1}
"""lib/utils.c get_time: microseconds per unit (no nanoseconds); a bare number is µs."""
GET_TIME64 = {"s": 10**9, "sec": 10**9, "secs": 10**9, "ms": 10**6, "msec": 10**6, "msecs": 10**6,
              "us": 1000, "usec": 1000, "usecs": 1000, "ns": 1, "nsec": 1, "nsecs": 1}
"""lib/utils.c get_time64: nanoseconds per unit; a bare number is ns."""
RATE_UNITS = {"bit": 1, "kbit": 10**3, "mbit": 10**6, "gbit": 10**9, "tbit": 10**12,
              "kibit": 2**10, "mibit": 2**20, "gibit": 2**30, "tibit": 2**40,
              "bps": 8, "kbps": 8 * 10**3, "mbps": 8 * 10**6, "gbps": 8 * 10**9, "tbps": 8 * 10**12,
              "kibps": 8 * 2**10, "mibps": 8 * 2**20, "gibps": 8 * 2**30, "tibps": 8 * 2**40}
"""lib/utils_math.c get_rate64: bits per second per unit, matched without case (so `kbps` is
kilobytes per second, as in tc); a bare number is bit/s."""
SIZE_UNITS = {"b": 1, "k": 1024, "kb": 1024, "m": 1024**2, "mb": 1024**2, "g": 1024**3, "gb": 1024**3,
              "kbit": 1024 // 8, "mbit": 1024**2 // 8, "gbit": 1024**3 // 8}
"""tc/tc_util.c get_size: bytes per unit, matched without case; a bare number is bytes."""
KEYWORDS = ("limit", "latency", "delay", "loss", "drop", "ecn", "reorder", "gap", "duplicate",
            "distribution", "corrupt", "rate", "slot", "seed")
"""In the order tc-netem tries them, which decides what an abbreviation means."""
REFUSED = {
    "ecn": "ecn marks a packet's IP header instead of dropping it; a datagram proxy sees no IP header",
}
_STRTOD = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
"""The decimal numbers C's strtod reads (its hex, inf and nan forms are refused here)."""


def tc_rule(version: str) -> str:
    """"us" or "ns": what a bare `delay`/`jitter` number means under iproute2 `version` ("6.8",
    "6.9.0", "iproute2-6.1.0" as `tc -V` says). iproute2 6.9 reads them with get_time64
    (nanoseconds), earlier versions with get_time (microseconds): "netem: use 64 bit value for
    latency and jitter", Stephen Hemminger, iproute2-next, 8 March 2024
    (<20240308171656.9034-2-stephen@networkplumber.org>), released in 6.9."""
    match = re.fullmatch(r"(?:iproute2-)?([0-9]{1,3})\.([0-9]{1,3})(?:\.[0-9]{1,3})?", version)
    if match is None:
        raise ValueError(f"{version[:40]!r} is not an iproute2 version (e.g. 6.8, as tc -V says)")
    return "ns" if (int(match[1]), int(match[2])) >= (6, 9) else "us"


class _Tokens:
    def __init__(self, line: str, key: str):
        try:
            self.items = shlex.split(line, comments=True)
        except ValueError as e:  # an unbalanced quote
            raise ConfigError(key, f"cannot be read as a shell would read it: {e}") from None
        self.at = 0
        self.key = key

    def error(self, token: str, why: str) -> ConfigError:
        return ConfigError(self.key, f"{token[:40]!r}: {why}")

    def next(self, what: str) -> str:
        if self.at >= len(self.items):
            previous = self.items[self.at - 1] if self.at else ""
            raise self.error(previous, f"needs {what} after it")
        self.at += 1
        return self.items[self.at - 1]

    def peek(self) -> str | None:
        return self.items[self.at] if self.at < len(self.items) else None

    def optional(self, parse, what: str, signed: bool = False) -> Any:
        """The next token parsed by `parse` if it is a number as tc sees one (its first character a
        digit, or also `-` if `signed`); else None, leaving it. A number that does not parse is an
        error, as in tc."""
        token = self.peek()
        if token is None or not _is_number(token, signed):
            return None
        self.at += 1
        try:
            return parse(token)
        except ValueError:
            raise self.error(token, f"is not {what}") from None

    def prefix_of(self, word: str) -> bool:
        """Whether the next token abbreviates `word` (tc's matches())."""
        token = self.peek()
        return token is not None and token != "" and word.startswith(token)


def _keyword(token: str) -> str | None:
    """The keyword `token` stands for, as tc's matches() reads an abbreviation."""
    for word in KEYWORDS:
        if token and word.startswith(token) and (word != "seed" or token == "seed"):
            return {"latency": "delay", "drop": "loss"}.get(word, word)
    return None


def _strtod(token: str) -> tuple[float, str]:
    """The number at the start of `token`, as a double, and what follows it (C's strtod)."""
    match = _STRTOD.match(token)
    if match is None:
        raise ValueError(token)
    value = float(match.group())
    if value != value or value in (float("inf"), float("-inf")):  # HUGE_VAL: out of range
        raise ValueError(token)
    return value, token[match.end():]


def _scaled(token: str, units: dict[str, int], bare: int) -> float:
    """A non-negative number times its unit's factor (matched without case), in double arithmetic."""
    value, unit = _strtod(token)
    factor = units.get(unit.lower()) if unit else bare
    if factor is None or value < 0:
        raise ValueError(token)
    return value * factor


def parse_time_ms(token: str, bare: str = "ns") -> float:
    """A tc time in ms: get_time64 (whole ns; `bare` "ns") or get_time (whole µs; `bare` "us")."""
    if bare == "ns":
        ns = int(_scaled(token, GET_TIME64, 1))
        return ns / 1e6
    us = _scaled(token, GET_TIME, 1)
    if us >= 2**32:  # beyond get_time's unsigned int
        raise ValueError(token)
    return int(us) / 1e3


def parse_percent(token: str) -> float:
    """A percentage, as a number of percent (lib/utils.c parse_percent: `25%` and `25` alike),
    exact to its last digit (so that a line and its table agree)."""
    value, rest = _strtod(token)
    if rest not in ("", "%") or not 0 <= value <= 100:
        raise ValueError(token)
    return float(Decimal(token[:len(token) - len(rest)]))


def parse_rate_kbps(token: str) -> float:
    """A rate in kbit/s; tc keeps whole bytes per second (get_rate64)."""
    if "%" in token:
        raise ValueError(token)
    bytes_per_s = int(_scaled(token, RATE_UNITS, 1) / 8)
    return bytes_per_s * 8 / 1000


def parse_size(token: str) -> int:
    """A size in bytes, or a count (tc's `limit` is read as a size too), as get_size reads it."""
    size = int(_scaled(token, SIZE_UNITS, 1))
    if size >= 2**32:
        raise ValueError(token)
    return size


_C_INTEGER = re.compile(r"([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)")


def parse_c_integer(token: str, bits: int = 32, signed: bool = False) -> int:
    """An integer as strtoul/strtol read it with base 0 (get_u32, get_s32): decimal, 0x hex,
    0 octal; within the `bits` of its field."""
    match = _C_INTEGER.fullmatch(token)
    if match is None or (match[1] == "-" and not signed):
        raise ValueError(token)
    digits = match[2]
    base = 16 if digits[:2].lower() == "0x" else 8 if digits[:1] == "0" and len(digits) > 1 else 10
    value = int(digits[2:] if base == 16 else digits, base) * (-1 if match[1] == "-" else 1)
    low, high = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)
    if not low <= value <= high:
        raise ValueError(token)
    return value


def parse_seed(token: str) -> int:
    """tc's `seed`: get_u64 in base 10, the whole u64 range."""
    if re.fullmatch(r"[0-9]+", token) is None or int(token) >= 2**64:
        raise ValueError(token)
    return int(token)


def _is_number(token: str, signed: bool = False) -> bool:
    """q_netem.c's NEXT_IS_NUMBER (its first character an ASCII digit), or NEXT_IS_SIGNED_NUMBER."""
    first = token[:1]
    return first != "" and (first in "0123456789" or (signed and first == "-"))


def parse_line(line: str, key: str = "tc", version: str = DEFAULT_TC_VERSION) -> dict[str, Any]:
    """The [netem.<direction>] keys a tc-netem option line stands for, read as iproute2 `version`
    reads it; ConfigError naming the token that is wrong."""
    if len(line) > MAX_LINE:
        raise ConfigError(key, f"is longer than {MAX_LINE} characters")
    try:
        bare = tc_rule(version)
    except ValueError as e:
        raise ConfigError(key, str(e)) from None
    tokens = _Tokens(line, key)
    if "netem" in tokens.items:  # a whole `tc qdisc add dev eth0 root netem …` line, pasted
        tokens.at = tokens.items.index("netem") + 1
    seen: set[str] = set()
    out: dict[str, Any] = {"semantics": "tc", "delay": {"kind": "tc", "delay_ms": 0.0},
                           "loss": {"kind": "bernoulli", "p": 0.0}}
    distribution = None

    def time_ms(token: str) -> float:
        return parse_time_ms(token, bare)

    while tokens.peek() is not None:
        token = tokens.next("a keyword")
        word = _keyword(token)
        if word is None:
            raise tokens.error(token, f"is not a tc-netem keyword; known: {', '.join(KEYWORDS)}")
        if word in REFUSED:
            raise tokens.error(token, REFUSED[word])
        if word in seen:
            raise tokens.error(token, "is given twice (tc would keep the last one)")
        seen.add(word)

        def need(parse, what: str) -> Any:
            value_token = tokens.next(what)
            try:
                return parse(value_token)
            except ValueError:
                raise tokens.error(value_token, f"is not {what}") from None

        if word == "limit":
            out["queue_limit"] = need(parse_size, "a number of packets")
        elif word == "delay":
            delay = out["delay"]
            delay["delay_ms"] = need(time_ms, "a time (e.g. 100ms)")
            jitter = tokens.optional(time_ms, "a time (the jitter)")
            if jitter is not None:
                delay["jitter_ms"] = jitter
                correlation = tokens.optional(parse_percent, "a percentage (the correlation)")
                if correlation is not None:
                    delay["correlation_pct"] = correlation
        elif word == "distribution":
            distribution = tokens.next("a distribution name or file")
        elif word == "loss":
            out["loss"] = _loss(tokens, need)
        elif word in ("duplicate", "corrupt"):
            out[word] = need(parse_percent, "a percentage") / 100
            correlation = tokens.optional(parse_percent, "a percentage (the correlation)")
            if correlation is not None:
                out[f"{word}_correlation_pct"] = correlation
        elif word == "reorder":
            out["reorder_pct"] = need(parse_percent, "a percentage")
            correlation = tokens.optional(parse_percent, "a percentage (the correlation)")
            if correlation is not None:
                out["reorder_correlation_pct"] = correlation
        elif word == "gap":
            out["reorder_gap"] = need(parse_c_integer, "a number of packets")
        elif word == "rate":
            out["rate_kbps"] = need(parse_rate_kbps, "a rate (e.g. 1mbit; tc's percent of a device rate "
                                                     "has no device here)")
            for name, signed in (("rate_overhead_bytes", True), ("rate_cell_bytes", False),
                                 ("rate_cell_overhead_bytes", True)):
                value = tokens.optional(lambda t, s=signed: parse_c_integer(t, 32, s), "a number of bytes", signed)
                if value is not None:
                    out[name] = value
        elif word == "seed":
            out["seed"] = need(parse_seed, "a seed (0 to 2^64 - 1)")
        elif word == "slot":
            out["slot"] = _slot(tokens, need)
    _check_as_tc(out, distribution, key)
    return out


def _check_as_tc(out: dict[str, Any], distribution: str | None, key: str) -> None:
    """q_netem.c's checks once the line is read, with its reasons."""
    delay = out["delay"]
    if out.get("reorder_pct"):
        if not delay["delay_ms"]:
            raise ConfigError(key, "reordering not possible without specifying some delay (as tc says)")
    elif out.get("reorder_gap"):
        raise ConfigError(key, "gap specified without reorder probability (as tc says)")
    if distribution is not None:
        if not delay["delay_ms"] or not delay.get("jitter_ms"):
            raise ConfigError(key, "distribution specified but no latency and jitter values (as tc says)")
        delay["distribution"] = distribution


def _slot(tokens: _Tokens, need) -> dict[str, Any]:
    """`slot MIN [MAX] [packets N] [bytes N]` or `slot distribution NAME DELAY JITTER [...]`; slot
    times are get_time64's (a bare number is ns)."""
    slot: dict[str, Any] = {}
    minimum = tokens.optional(parse_time_ms, "a time (the shortest time between slots)")
    if minimum is not None:
        slot["min_ms"] = minimum
        longest = tokens.optional(parse_time_ms, "a time (the longest time between slots)")
        if longest is not None and longest < minimum:
            raise tokens.error(tokens.items[tokens.at - 1], "is shorter than the slot's minimum (tc: "
                                                            "illegal slot max_delay)")
        slot["max_ms"] = minimum if longest is None else longest  # one value: a fixed gap, as tc
    else:
        word = tokens.next("a slot time or distribution")
        if word != "distribution":
            raise tokens.error(word, "is not a slot time or `distribution` (tc: unknown slot parameter)")
        slot["distribution"] = tokens.next("a distribution name or file")
        slot["delay_ms"] = need(parse_time_ms, "a time (the slot delay)")
        slot["jitter_ms"] = need(parse_time_ms, "a time (the slot jitter)")
        if not slot["jitter_ms"] > 0:
            raise tokens.error(tokens.items[tokens.at - 1], "is not a positive jitter (as tc says)")
    for name, parse in (("packets", parse_c_integer), ("bytes", parse_size)):
        if tokens.prefix_of(name):
            tokens.at += 1
            slot[name] = need(parse, f"a number of {name}")
    return slot


def _loss(tokens: _Tokens, need) -> dict[str, Any]:
    model = tokens.next("a loss model or percentage")
    if _is_number(model):  # tc's older syntax: `loss 1%` is `loss random 1%`
        tokens.at -= 1
        model = "random"
    elif model not in ("random", "state", "gemodel"):
        raise tokens.error(model, "is not random, state, gemodel or a percentage (tc: unknown loss parameter)")
    if model == "random":
        loss = {"kind": "tc_random", "p_pct": need(parse_percent, "a percentage")}
        correlation = tokens.optional(parse_percent, "a percentage (the correlation)")
        if correlation is not None:
            loss["correlation_pct"] = correlation
        return loss
    if model == "state":
        p13 = need(parse_percent, "a percentage (p13)")
        loss = {"kind": "tc_state", "p13_pct": p13, "p31_pct": float(Decimal(100) - Decimal(repr(p13)))}
        for name in ("p31_pct", "p32_pct", "p23_pct", "p14_pct"):
            value = tokens.optional(parse_percent, f"a percentage ({name[:3]})")
            if value is None:
                break
            loss[name] = value
        return loss
    p = need(parse_percent, "a percentage (p)")
    loss = {"kind": "tc_gemodel", "p_pct": p, "r_pct": float(Decimal(100) - Decimal(repr(p)))}
    for name in ("r_pct", "one_minus_h_pct", "one_minus_k_pct"):
        value = tokens.optional(parse_percent, "a percentage")
        if value is None:
            break
        loss[name] = value
    return loss


def _num(x: float) -> str:
    """The shortest text that parses back to `x`."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def _time(ms: float) -> str:
    """A time in the largest of ms, us and ns that holds it whole: what parse_line reads back to
    the same ns (a decimal ms would be truncated to the ns below it, as tc truncates)."""
    ns = round(ms * 1e6)
    for scale, unit in ((10**6, "ms"), (10**3, "us")):
        if ns % scale == 0:
            return f"{ns // scale}{unit}"
    return f"{ns}ns"


def _pct(x: float) -> str:
    return f"{_num(x)}%"


def _fraction_pct(fraction: float) -> str:
    """A probability in [0, 1] as the percentage that parses back to it exactly."""
    text = format(Decimal(repr(float(fraction))) * 100, "f")
    text = text.rstrip("0").rstrip(".") if "." in text else text
    return f"{text}%"


def format_line(table: dict[str, Any]) -> str:
    """The tc-netem line of a direction's keys (with tc semantics): what `parse_line` reads back."""
    parts: list[str] = []
    if table.get("queue_limit", TC_DEFAULT_LIMIT) != TC_DEFAULT_LIMIT:
        parts += ["limit", str(table["queue_limit"])]
    delay = table.get("delay", {})
    if delay.get("kind") != "tc":
        raise ValueError("only a delay of kind 'tc' has a tc line")
    if delay.get("delay_ms"):
        parts += ["delay", _time(delay["delay_ms"])]
        if delay.get("jitter_ms"):
            parts.append(_time(delay["jitter_ms"]))
            if delay.get("correlation_pct"):
                parts.append(_pct(delay["correlation_pct"]))
            if delay.get("distribution", "uniform") != "uniform":
                parts += ["distribution", delay["distribution"]]
    loss = table.get("loss", {})
    if loss.get("kind") == "tc_random":
        parts += ["loss", "random", _pct(loss["p_pct"])]
        if loss.get("correlation_pct"):
            parts.append(_pct(loss["correlation_pct"]))
    elif loss.get("kind") == "tc_state":
        parts += ["loss", "state"] + [_pct(loss.get(n, d)) for n, d in (
            ("p13_pct", 0.0), ("p31_pct", 100.0), ("p32_pct", 0.0), ("p23_pct", 100.0), ("p14_pct", 0.0))]
    elif loss.get("kind") == "tc_gemodel":
        parts += ["loss", "gemodel"] + [_pct(loss.get(n, d)) for n, d in (
            ("p_pct", 1.0), ("r_pct", 99.0), ("one_minus_h_pct", 100.0), ("one_minus_k_pct", 0.0))]
    elif loss.get("kind") not in ("bernoulli", "tc_random") or loss.get("p"):
        raise ValueError(f"the loss model {loss.get('kind')!r} has no tc line")
    for word in ("duplicate", "corrupt"):
        if table.get(word) or table.get(f"{word}_correlation_pct"):
            parts += [word, _fraction_pct(table.get(word, 0.0))]
            if table.get(f"{word}_correlation_pct"):
                parts.append(_pct(table[f"{word}_correlation_pct"]))
    if table.get("reorder_pct") or table.get("reorder_correlation_pct") or table.get("reorder_gap"):
        parts += ["reorder", _pct(table["reorder_pct"])]
        if table.get("reorder_correlation_pct"):
            parts.append(_pct(table["reorder_correlation_pct"]))
        if table.get("reorder_gap"):
            parts += ["gap", str(table["reorder_gap"])]
    if table.get("rate_kbps"):
        parts += ["rate", f"{_num(table['rate_kbps'])}kbit"]
        extras = [table.get(n, 0) for n in ("rate_overhead_bytes", "rate_cell_bytes", "rate_cell_overhead_bytes")]
        while extras and extras[-1] == 0:
            extras.pop()
        parts += [str(v) for v in extras]
    slot = table.get("slot")
    if slot:
        parts.append("slot")
        if slot.get("distribution"):
            parts += ["distribution", slot["distribution"], _time(slot.get("delay_ms", 0.0)),
                      _time(slot.get("jitter_ms", 0.0))]
        else:
            parts += [_time(slot.get("min_ms", 0.0)), _time(slot.get("max_ms", 0.0))]
        for name in ("packets", "bytes"):
            if slot.get(name):
                parts += [name, str(slot[name])]
    if table.get("seed") is not None:
        parts += ["seed", str(table["seed"])]
    return " ".join(parts)


UINT32_MAX = 2**32 - 1


def _shown_percent(percent: float) -> str:
    """A percentage as `tc qdisc show` prints it: quantised to the kernel's u32, then %g."""
    return f"{100.0 * round(percent / 100 * UINT32_MAX) / UINT32_MAX:g}%"


def _shown_time(ms: float, rule: str) -> str:
    """A time as `tc qdisc show` prints it: sprint_time64 (6.9 on) or print_time (before)."""
    if rule == "ns":
        ns = round(ms * 1e6)
        for scale, unit in ((10**9, "s"), (10**6, "ms"), (10**3, "us")):
            if ns >= scale:
                return f"{ns / scale:.3g}{unit}"
        return f"{ns}ns"
    us = round(ms * 1e3)
    for scale, unit in ((10**6, "s"), (10**3, "ms")):
        if us >= scale:
            return f"{us / scale:.3g}{unit}"
    return f"{us}us"


def _shown_rate(kbps: float) -> str:
    """A rate as tc's sprint_rate prints it (whole bytes per second, in bits, SI steps)."""
    rate = int(kbps * 1000 / 8) * 8
    units = ("", "K", "M", "G", "T")
    i = 0
    while i < len(units) - 1 and rate >= 1000 and not (rate % 1000 and rate < 1000 * 1000):
        rate //= 1000
        i += 1
    return f"{rate}{units[i]}bit"


def _shown_loss(loss: dict[str, Any]) -> list[str]:
    if loss.get("kind") == "tc_random" and loss.get("p_pct"):
        shown = [f"loss {_shown_percent(loss['p_pct'])}"]
        return shown + ([_shown_percent(loss["correlation_pct"])] if loss.get("correlation_pct") else [])
    fields = {"tc_state": (("p13", "p13_pct", 0.0), ("p31", "p31_pct", 100.0), ("p32", "p32_pct", 0.0),
                           ("p23", "p23_pct", 100.0), ("p14", "p14_pct", 0.0)),
              "tc_gemodel": (("p", "p_pct", 1.0), ("r", "r_pct", 99.0), ("1-h", "one_minus_h_pct", 100.0),
                             ("1-k", "one_minus_k_pct", 0.0))}.get(loss.get("kind", ""))
    if fields is None:
        return []
    model = "state" if loss["kind"] == "tc_state" else "gemodel"
    return [f"loss {model}", *(f"{label} {_shown_percent(loss.get(name, default))}" for label, name, default in fields)]


def show_line(table: dict[str, Any], version: str = DEFAULT_TC_VERSION) -> str:
    """A direction's keys (tc semantics) as `tc qdisc show` prints its netem options (q_netem.c's
    netem_print_opt: its fields, order and formats); for comparing with what tc itself shows."""
    rule = tc_rule(version)
    parts = [f"limit {table.get('queue_limit', TC_DEFAULT_LIMIT)}"]
    delay = table.get("delay", {})
    if delay.get("delay_ms"):
        parts.append(f"delay {_shown_time(delay['delay_ms'], rule)}")
        if delay.get("jitter_ms"):
            parts.append(f" {_shown_time(delay['jitter_ms'], rule)}")  # tc prints two spaces
            if delay.get("correlation_pct"):
                parts.append(_shown_percent(delay["correlation_pct"]))
    parts += _shown_loss(table.get("loss", {}))
    for word, key in (("duplicate", "duplicate"), ("reorder", "reorder_pct"), ("corrupt", "corrupt")):
        value = table.get(key, 0.0) * (1 if key == "reorder_pct" else 100)
        if value:
            parts.append(f"{word} {_shown_percent(value)}")
            correlation = table.get(f"{word}_correlation_pct", 0.0)
            if correlation:
                parts.append(_shown_percent(correlation))
    if table.get("seed") is not None:
        parts.append(f"seed {table['seed']}")
    if table.get("rate_kbps"):
        parts.append(f"rate {_shown_rate(table['rate_kbps'])}")
        for label, key in (("packetoverhead", "rate_overhead_bytes"), ("cellsize", "rate_cell_bytes"),
                           ("celloverhead", "rate_cell_overhead_bytes")):
            if table.get(key):
                parts.append(f"{label} {table[key]}")
    slot = table.get("slot")
    if slot:
        distribution = bool(slot.get("distribution"))
        times = ("delay_ms", "jitter_ms") if distribution else ("min_ms", "max_ms")
        parts.append(" ".join(["slot distribution" if distribution else "slot",
                               *(_shown_time(slot.get(t, 0.0), "ns") for t in times)]))
        parts += [f"{name} {slot[name]}" for name in ("packets", "bytes") if slot.get(name)]
    gap = table.get("reorder_gap") or (1 if table.get("reorder_pct") else 0)
    if gap:
        parts.append(f"gap {gap}")
    return " ".join(parts)
