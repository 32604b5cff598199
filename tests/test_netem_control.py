"""netem's live control protocol, sans-I/O (SPEC §8)."""

import json

from common import codec
from netem import control
from netem.core import LOST, Link, LinkConfig
from netem.models import BernoulliLoss, ConstantDelay


def ask(links, request):
    raw = request if isinstance(request, bytes) else json.dumps(request).encode()
    return json.loads(control.handle(raw, links))


def links():
    return {"master_to_slave": Link(LinkConfig(delay=ConstantDelay(100.0)), 1),
            "slave_to_master": Link(LinkConfig(), 2)}


def test_stats_report_seeds_configs_and_counts():
    ls = links()
    ls["master_to_slave"].submit(codec.encode(codec.Kind.CONTROL, 1, 0, 0, [0.0]), 0)
    reply = ask(ls, {"op": "stats"})
    assert reply["ok"] and set(reply["links"]) == set(ls)
    m2s = reply["links"]["master_to_slave"]
    assert m2s["seed"] == 1 and m2s["config"]["delay"] == {"kind": "constant", "delay_ms": 100.0}
    assert m2s["stats"]["received"] == 1


def test_a_valid_change_applies_to_later_packets_only():
    ls = links()
    link = ls["master_to_slave"]
    link.submit(codec.encode(codec.Kind.CONTROL, 1, 0, 0, [0.0]), 0)
    reply = ask(ls, {"op": "set", "direction": "master_to_slave",
                     "config": {"loss": {"kind": "bernoulli", "p": 1.0}, "delay": {"delay_ms": 300.0}}})
    assert reply["ok"] and reply["config"]["loss"]["p"] == 1.0
    assert reply["config"]["delay"] == {"kind": "constant", "delay_ms": 300.0}  # merged
    assert link.next_release_ns() == 100_000_000  # the queued packet keeps its time
    link.submit(codec.encode(codec.Kind.CONTROL, 1, 1, 0, [0.0]), 1_000_000)
    assert link.fates[-1][5] == LOST


def test_a_bad_change_is_refused_whole_and_names_the_key():
    ls = links()
    before = ls["slave_to_master"].config
    reply = ask(ls, {"op": "set", "direction": "slave_to_master",
                     "config": {"duplicate": 0.5, "loss": {"kind": "bernoulli", "p": 7}}})
    assert not reply["ok"] and "netem.slave_to_master.loss.p" in reply["error"]
    assert ls["slave_to_master"].config is before  # the valid half was not applied either


def test_junk_requests_get_an_error_reply_and_never_raise():
    ls = links()
    for junk in (b"", b"\xff\xfe", b"[1, 2]", b'{"op": "reboot"}', b"{" * 10_000,
                 json.dumps({"op": "set", "direction": "sideways", "config": {}}).encode(),
                 json.dumps({"op": "set", "direction": "master_to_slave", "config": 3}).encode(),
                 json.dumps({"op": "set", "direction": "master_to_slave",
                             "config": {"seed": 5}}).encode()):
        reply = ask(ls, junk)
        assert reply["ok"] is False and reply["error"]
    assert ls["master_to_slave"].config == LinkConfig(delay=ConstantDelay(100.0))
    assert isinstance(ls["master_to_slave"].config.loss, BernoulliLoss)
