"""netem's live control protocol, sans-I/O (netem/control.py): what it does, and what it refuses."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telemu.common import auth, codec
from telemu.common.config import RunConfig
from telemu.netem import control
from telemu.netem.config import LinkConfig, NetemConfig, netem_setup
from telemu.netem.control import ControlEndpoint
from telemu.netem.link import Outcome
from telemu.netem.models import BernoulliLoss, ConstantDelay
from telemu.netem.pair import NetemPair

PADDED = 1200


def pair():
    return NetemPair(netem_setup(RunConfig(), NetemConfig(
        master_to_slave=LinkConfig(delay=ConstantDelay(100.0), seed=1), slave_to_master=LinkConfig(seed=2))))


def ask(endpoint, request, now_ns=0, pad=True):
    raw = request if isinstance(request, bytes) else json.dumps(request).encode()
    if pad and not isinstance(request, bytes):
        raw = json.dumps({**request, "pad": "." * PADDED}).encode()
    reply = endpoint.handle(raw, now_ns, 0)
    return None if reply is None else json.loads(reply)


def test_stats_report_seeds_configs_and_counts():
    p = pair()
    p.submit("master", codec.encode(codec.Kind.CONTROL, 1, 0, 0, [0.0]), 0)
    reply = ask(ControlEndpoint(p), {"op": "stats"})
    assert reply["ok"] and set(reply["links"]) == set(p.links)
    m2s = reply["links"]["master_to_slave"]
    assert m2s["seed"] == 1 and m2s["config"]["delay"] == {"kind": "constant", "delay_ms": 100.0}
    assert m2s["stats"]["received"] == 1


def test_a_valid_change_applies_to_later_packets_only():
    p = pair()
    link = p.links["master_to_slave"]
    link.submit(codec.encode(codec.Kind.CONTROL, 1, 0, 0, [0.0]), 0)
    reply = ask(ControlEndpoint(p), {"op": "set", "direction": "master_to_slave",
                                     "config": {"loss": {"kind": "bernoulli", "p": 1.0},
                                                "delay": {"delay_ms": 300.0}}})
    assert reply["ok"] and reply["config"]["loss"]["p"] == 1.0
    assert reply["config"]["delay"] == {"kind": "constant", "delay_ms": 300.0}  # merged
    assert link.next_release_ns() == 100_000_000  # the queued packet keeps its time
    link.submit(codec.encode(codec.Kind.CONTROL, 1, 1, 0, [0.0]), 1_000_000)
    assert link.fates[-1].outcome == Outcome.LOST


def test_a_bad_change_is_refused_whole_and_names_the_key():
    p = pair()
    before = p.links["slave_to_master"].config
    reply = ask(ControlEndpoint(p), {"op": "set", "direction": "slave_to_master",
                                     "config": {"duplicate": 0.5, "loss": {"kind": "bernoulli", "p": 7}}})
    assert not reply["ok"] and "netem.slave_to_master.loss.p" in reply["error"]
    assert p.links["slave_to_master"].config is before  # the valid half was not applied either


@pytest.mark.parametrize("change, key", [
    ({"delay": {"kind": "constant", "delay_ms": 1e308}}, "delay.delay_ms"),
    ({"delay": {"kind": "pareto", "shape": 0.001}}, "delay.shape"),
    ({"rate_kbps": 1e-300}, "rate_kbps"),
    ({"queue_limit": 10**12}, "queue_limit"),
])
def test_values_netem_cannot_run_are_refused(change, key):
    p = pair()
    reply = ask(ControlEndpoint(p), {"op": "set", "direction": "master_to_slave", "config": change})
    assert not reply["ok"] and f"netem.master_to_slave.{key}" in reply["error"]


def test_a_running_netem_reads_no_file(tmp_path):
    trace = tmp_path / "trace.csv"
    trace.write_text("100\n200\n")
    p = pair()
    reply = ask(ControlEndpoint(p), {"op": "set", "direction": "master_to_slave",
                                     "config": {"delay": {"kind": "trace", "path": str(trace)}}})
    assert not reply["ok"] and "reads no file" in reply["error"]


def test_junk_requests_get_an_error_reply_and_never_raise():
    p = pair()
    endpoint = ControlEndpoint(p)
    for junk in (b"\xff\xfe" * 300, b"[1, 2]".ljust(600), b'{"op": "reboot"}'.ljust(600),
                 b"[" * 1400, b"{" * 1400,
                 json.dumps({"op": "set", "direction": "sideways", "config": {}, "pad": "." * 500}).encode(),
                 json.dumps({"op": "set", "direction": "master_to_slave", "config": 3,
                             "pad": "." * 500}).encode(),
                 json.dumps({"op": "set", "direction": "master_to_slave", "config": {"seed": 5},
                             "pad": "." * 500}).encode(),
                 json.dumps({"op": "set", "direction": "master_to_slave", "config": {"delay": 5},
                             "pad": "." * 500}).encode()):
        reply = ask(endpoint, junk)
        assert reply["ok"] is False and reply["error"]
    assert p.links["master_to_slave"].config == LinkConfig(delay=ConstantDelay(100.0), seed=1)
    assert isinstance(p.links["master_to_slave"].config.loss, BernoulliLoss)


def test_without_a_key_a_reply_is_at_most_three_times_its_request():
    endpoint = ControlEndpoint(pair())
    small = json.dumps({"op": "stats"}).encode()
    reply = endpoint.handle(small, 0, 0)
    assert reply is not None and len(reply) <= control.AMPLIFICATION * len(small)
    assert json.loads(reply) == {"ok": False, "error": "pad"}
    assert endpoint.handle(b"{}", 0, 0) is None  # too small even for that
    padded = json.dumps({"op": "stats", "pad": "." * PADDED}).encode()
    assert json.loads(endpoint.handle(padded, 1, 0))["ok"]


def test_requests_beyond_the_rate_are_dropped_unanswered():
    endpoint = ControlEndpoint(pair())
    answered = sum(ask(endpoint, {"op": "stats"}, now_ns=i * 1000) is not None for i in range(200))
    assert answered == control.BURST
    assert endpoint.counts["rate_limited"] == 200 - control.BURST
    # A second later the bucket has refilled by RATE_PER_S.
    later = sum(ask(endpoint, {"op": "stats"}, now_ns=10**9 + i) is not None for i in range(100))
    assert later == control.RATE_PER_S


def test_with_a_key_only_sealed_fresh_requests_are_served():
    key = auth.derive(b"secret", "control")
    endpoint = ControlEndpoint(pair(), key)
    wall = 10**18
    good = {"op": "stats", "t_ns": wall, "nonce": "a" * 16}
    sealed = auth.seal(key, json.dumps(good).encode())
    reply = endpoint.handle(sealed, 0, wall)
    assert json.loads(auth.unseal(key, reply))["ok"]
    assert endpoint.handle(json.dumps(good).encode(), 1, wall) is None  # unsealed
    assert endpoint.handle(auth.seal(auth.derive(b"other", "control"), json.dumps(good).encode()),
                           2, wall) is None
    replayed = json.loads(auth.unseal(key, endpoint.handle(sealed, 3, wall)))
    assert not replayed["ok"] and "nonce" in replayed["error"]
    stale = auth.seal(key, json.dumps({**good, "nonce": "b" * 16}).encode())
    old = json.loads(auth.unseal(key, endpoint.handle(stale, 4, wall + 60 * 10**9)))
    assert not old["ok"] and "t_ns" in old["error"]


@pytest.mark.slow
@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=2000) | st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(
        st.sampled_from(["op", "direction", "config", "delay", "loss", "kind", "p", "seed", "pad",
                         "delay_ms", "rate_kbps", "queue_limit"]) | st.text(max_size=5),
        children, max_size=4), max_leaves=20).map(lambda v: json.dumps(v).encode()))
def test_fuzzed_requests_never_raise(request_bytes):
    endpoint = ControlEndpoint(pair())
    reply = endpoint.handle(request_bytes, 0, 0)
    assert reply is None or isinstance(json.loads(reply), dict)
    for link in endpoint.pair.links.values():
        link.submit(codec.encode(codec.Kind.CONTROL, 1, 0, 0, [0.0]), 0)  # still runs
        link.release_due(1 << 60)
