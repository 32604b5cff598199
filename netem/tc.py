"""tc-netem's language for one direction: `parse_line` turns the options of a `tc qdisc … netem`
line into the keys of a [netem.<direction>] table, and `format_line` prints them back
(docs/netem.md has the side-by-side table).

    delay 100ms 20ms 25% distribution paretonormal loss 0.3% 25%

The grammar is the tc-netem man page's: keywords may be abbreviated as tc
allows (`del` for `delay`), times take tc's units (a bare number is µs),
percentages may drop their `%`, and rates take tc's bit and byte units (a
bare number is bit/s). Each keyword may appear once. A keyword that cannot
apply to a datagram proxy is refused with the reason, and so is anything
unknown: nothing is silently ignored. Numbers go through `decimal`, so a
line, its table and the line printed back agree to the last bit.
"""

from __future__ import annotations

from decimal import Decimal
from typing import Any

from telemu.common.schema import ConfigError

TC_DEFAULT_LIMIT = 1000
"""tc-netem's default queue limit, in packets (also telemu's queue_limit default)."""
MAX_LINE = 4096
TIME_UNITS: dict[str, int | Decimal] = {"s": 1000, "sec": 1000, "secs": 1000, "ms": 1, "msec": 1, "msecs": 1,
              "us": Decimal("0.001"), "usec": Decimal("0.001"), "usecs": Decimal("0.001"),
              "ns": Decimal("0.000001"), "nsec": Decimal("0.000001"), "nsecs": Decimal("0.000001")}
"""Milliseconds per unit; tc reads a bare number as µs."""
RATE_UNITS = {"bit": 1, "kbit": 10**3, "mbit": 10**6, "gbit": 10**9, "tbit": 10**12,
              "kibit": 2**10, "mibit": 2**20, "gibit": 2**30, "tibit": 2**40,
              "bps": 8, "kbps": 8 * 10**3, "mbps": 8 * 10**6, "gbps": 8 * 10**9, "tbps": 8 * 10**12,
              "kibps": 8 * 2**10, "mibps": 8 * 2**20, "gibps": 8 * 2**30, "tibps": 8 * 2**40}
"""Bits per second per unit; tc reads a bare number as bit/s."""
KEYWORDS = ("limit", "latency", "delay", "loss", "drop", "ecn", "reorder", "gap", "duplicate",
            "distribution", "corrupt", "rate", "slot", "seed")
"""In the order tc-netem tries them, which decides what an abbreviation means."""
REFUSED = {
    "ecn": "ecn marks a packet's IP header instead of dropping it; a datagram proxy sees no IP header",
}


class _Tokens:
    def __init__(self, line: str, key: str):
        self.items = line.split()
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

    def optional(self, parse) -> Any:
        """The next token parsed by `parse`, if it parses; else None, leaving it."""
        token = self.peek()
        if token is None or _keyword(token) is not None:
            return None
        try:
            value = parse(token)
        except ValueError:
            return None
        self.at += 1
        return value


def _keyword(token: str) -> str | None:
    """The keyword `token` stands for, as tc's matches() reads an abbreviation."""
    for word in KEYWORDS:
        if word.startswith(token) and (word != "seed" or token == "seed"):
            return {"latency": "delay", "drop": "loss"}.get(word, word)
    return None


def _decimal(text: str) -> Decimal:
    try:
        value = Decimal(text)
    except ArithmeticError:  # InvalidOperation, and any other signal decimal raises
        raise ValueError(text) from None
    if not value.is_finite():
        raise ValueError(text)
    return value


def parse_time_ms(token: str) -> float:
    number = token.rstrip("abcdefghijklmnopqrstuvwxyz")
    unit = token[len(number):]
    if unit and unit not in TIME_UNITS:
        raise ValueError(token)
    try:
        return float(_decimal(number) * TIME_UNITS.get(unit, Decimal("0.001")))
    except ArithmeticError:  # beyond decimal's exponent range
        raise ValueError(token) from None


def parse_percent(token: str) -> float:
    """A percentage, as a number of percent (tc's `25%` and `25` alike)."""
    value = _decimal(token[:-1] if token.endswith("%") else token)
    if not 0 <= value <= 100:
        raise ValueError(token)
    return float(value)


def parse_rate_kbps(token: str) -> float:
    if token.endswith("%"):
        raise ValueError(token)
    number = token.rstrip("abcdefghijklmnopqrstuvwxyz")
    unit = token[len(number):]
    if unit and unit not in RATE_UNITS:
        raise ValueError(token)
    try:
        return float(_decimal(number) * RATE_UNITS.get(unit, 1) / 1000)
    except ArithmeticError:
        raise ValueError(token) from None


def parse_int(token: str) -> int:
    try:
        return int(token, 10)
    except ValueError:
        raise ValueError(token) from None


def parse_line(line: str, key: str = "tc") -> dict[str, Any]:
    """The [netem.<direction>] keys a tc-netem option line stands for; ConfigError naming the
    token that is wrong."""
    if len(line) > MAX_LINE:
        raise ConfigError(key, f"is longer than {MAX_LINE} characters")
    tokens = _Tokens(line, key)
    if "netem" in tokens.items:  # a whole `tc qdisc add dev eth0 root netem …` line, pasted
        tokens.at = tokens.items.index("netem") + 1
    seen: set[str] = set()
    out: dict[str, Any] = {"semantics": "tc", "delay": {"kind": "tc", "delay_ms": 0.0},
                           "loss": {"kind": "bernoulli", "p": 0.0}}
    distribution = None
    while tokens.peek() is not None:
        token = tokens.next("a keyword")
        word = _keyword(token)
        if word is None:
            raise tokens.error(token, f"is not a tc-netem keyword; known: {', '.join(KEYWORDS)}")
        if word in REFUSED:
            raise tokens.error(token, REFUSED[word])
        if word in seen:
            raise tokens.error(token, "is given twice")
        seen.add(word)

        def need(parse, what: str) -> Any:
            value_token = tokens.next(what)
            try:
                return parse(value_token)
            except ValueError:
                raise tokens.error(value_token, f"is not {what}") from None

        if word == "limit":
            out["queue_limit"] = need(parse_int, "a number of packets")
        elif word == "delay":
            delay = out["delay"]
            delay["delay_ms"] = need(parse_time_ms, "a time (e.g. 100ms)")
            jitter = tokens.optional(parse_time_ms)
            if jitter is not None:
                delay["jitter_ms"] = jitter
                correlation = tokens.optional(parse_percent)
                if correlation is not None:
                    delay["correlation_pct"] = correlation
        elif word == "distribution":
            distribution = tokens.next("a distribution name or file")
        elif word == "loss":
            out["loss"] = _loss(tokens, need)
        elif word in ("duplicate", "corrupt"):
            out[word] = need(parse_percent, "a percentage") / 100
            correlation = tokens.optional(parse_percent)
            if correlation is not None:
                out[f"{word}_correlation_pct"] = correlation
        elif word == "reorder":
            out["reorder_pct"] = need(parse_percent, "a percentage")
            correlation = tokens.optional(parse_percent)
            if correlation is not None:
                out["reorder_correlation_pct"] = correlation
        elif word == "gap":
            out["reorder_gap"] = need(parse_int, "a number of packets")
        elif word == "rate":
            out["rate_kbps"] = need(parse_rate_kbps, "a rate (e.g. 1mbit)")
            for name in ("rate_overhead_bytes", "rate_cell_bytes", "rate_cell_overhead_bytes"):
                value = tokens.optional(parse_int)
                if value is None:
                    break
                out[name] = value
        elif word == "seed":
            out["seed"] = need(parse_int, "a seed")
        elif word == "slot":
            out["slot"] = _slot(tokens, need)
    delay = out["delay"]
    if distribution is not None:
        if not delay["delay_ms"] or not delay.get("jitter_ms"):
            raise ConfigError(key, "distribution needs a delay and a jitter (as tc says)")
        delay["distribution"] = distribution
    if "reorder_gap" in out and "reorder_pct" not in out:
        out["reorder_pct"] = 100.0  # a gap alone reorders every gap-th packet (sch_netem.c)
    if "reorder_pct" in out and not delay["delay_ms"]:
        raise ConfigError(key, "reordering needs some delay (as tc says)")
    return out


def _slot(tokens: _Tokens, need) -> dict[str, Any]:
    """`slot MIN [MAX] [packets N] [bytes N]` or `slot distribution NAME DELAY JITTER [...]`."""
    slot: dict[str, Any] = {}
    if tokens.peek() == "distribution":
        tokens.at += 1
        slot["distribution"] = tokens.next("a distribution name or file")
        slot["delay_ms"] = need(parse_time_ms, "a time (the slot delay)")
        slot["jitter_ms"] = need(parse_time_ms, "a time (the slot jitter)")
    else:
        slot["min_ms"] = need(parse_time_ms, "a time (the shortest time between slots)")
        longest = tokens.optional(parse_time_ms)
        slot["max_ms"] = slot["min_ms"] if longest is None else longest  # one value: a fixed gap, as tc
    for name in ("packets", "bytes"):
        if tokens.peek() == name:
            tokens.at += 1
            slot[name] = need(parse_int, f"a number of {name}")
    return slot


def _loss(tokens: _Tokens, need) -> dict[str, Any]:
    kind = tokens.peek()
    if kind is not None and kind in ("random", "state", "gemodel"):
        tokens.at += 1
    else:
        kind = "random"
    if kind == "random":
        loss = {"kind": "tc_random", "p_pct": need(parse_percent, "a percentage")}
        correlation = tokens.optional(parse_percent)
        if correlation is not None:
            loss["correlation_pct"] = correlation
        return loss
    if kind == "state":
        p13 = need(parse_percent, "a percentage (p13)")
        loss = {"kind": "tc_state", "p13_pct": p13, "p31_pct": float(Decimal(100) - Decimal(repr(p13)))}
        for name in ("p31_pct", "p32_pct", "p23_pct", "p14_pct"):
            value = tokens.optional(parse_percent)
            if value is None:
                break
            loss[name] = value
        return loss
    p = need(parse_percent, "a percentage (p)")
    loss = {"kind": "tc_gemodel", "p_pct": p, "r_pct": float(Decimal(100) - Decimal(repr(p)))}
    for name in ("r_pct", "one_minus_h_pct", "one_minus_k_pct"):
        value = tokens.optional(parse_percent)
        if value is None:
            break
        loss[name] = value
    return loss


def _num(x: float) -> str:
    """The shortest text that parses back to `x`."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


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
        parts += ["delay", f"{_num(delay['delay_ms'])}ms"]
        if delay.get("jitter_ms"):
            parts.append(f"{_num(delay['jitter_ms'])}ms")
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
            parts += ["distribution", slot["distribution"], f"{_num(slot.get('delay_ms', 0.0))}ms",
                      f"{_num(slot.get('jitter_ms', 0.0))}ms"]
        else:
            parts += [f"{_num(slot.get('min_ms', 0.0))}ms", f"{_num(slot.get('max_ms', 0.0))}ms"]
        for name in ("packets", "bytes"):
            if slot.get(name):
                parts += [name, str(slot[name])]
    if table.get("seed") is not None:
        parts += ["seed", str(table["seed"])]
    return " ".join(parts)
