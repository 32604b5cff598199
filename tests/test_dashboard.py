"""The dashboard, fed telemetry by hand and drawn in a fixed-size console (the live one is
drawn in a real 80x24 terminal in tests/test_realtime.py)."""

import math

from rich.cells import cell_len

from telemu.dashboard import SPARK, Board, plain_line
from telemu.launcher import dashboard_text

L = 400


def board(**kwargs) -> Board:
    b = Board("a title", "asp", 30.0, L, L, 1.0, 1000, **kwargs)
    b.control = "127.0.0.1:54321"
    return b


def feed(b, seconds=12.0, r=math.sin, act=None, ideal=None, state="RUNNING", lost_share=lambda t: 0.0,
         netem=True, start=0.0):
    """Telemetry as the processes send it: 15 a second, the slave L_c ticks after the master."""
    lost = 0
    for i in range(int(start * 15), int((start + seconds) * 15)):
        now = i / 15
        k = round(now * 1000)
        t = k / 1000
        b.update({"p": "master", "k": k, "t": t, "r": r(t), "theta_hat": r(t), "u": 1.25,
                  "theta_ideal": (ideal or r)(t), "late_p99_us": 42.0, "overruns": 0,
                  "state": "RUNNING", "occupancy": 280, "underruns": 0, "late": 0, "duplicates": 0,
                  "delay_ms": 250.0}, now=now)
        ks = k + L
        theta = (act or (lambda t: r(t - L / 1000)))(ks / 1000)
        b.update({"p": "slave", "k": ks, "t": ks / 1000, "theta_model": theta, "theta_act": theta,
                  "u_slv": 1.0, "u_aux": -0.05, "load": 2.5, "late_p99_us": 40.0, "overruns": 1,
                  "state": state, "occupancy": 275, "underruns": 0, "late": 1, "duplicates": 2,
                  "delay_ms": 180.0}, now=now)
        lost += round(67 * lost_share(t))
        if netem:
            b.update({"p": "netem", "t": t, "release_p99_us": 55.0, "early": 0, "links": {
                d: {"seed": 2747289281 + j, "received": k, "lost": lost, "reordered": int(0.9 * (k - lost)),
                    "delivered": k - lost, "min_delay_ms": 100.0, "mean_delay_ms": 250.0,
                    "max_delay_ms": 399.0} for j, d in enumerate(("master_to_slave", "slave_to_master"))}},
                     now=now)
    return b


def frame(b, width=80, now=None, styles=False):
    text = dashboard_text(b, width=width, now=b.elapsed_s if now is None else now, styles=styles)
    if not styles:
        lines = text.rstrip("\n").splitlines()
        assert len(lines) <= 24 and max(cell_len(line) for line in lines) <= width
    return text


def row(text, label):
    return next(line for line in text.splitlines() if f"│ {label} " in line)


def after(text, label, n=2):
    """The n words after `label` on its line."""
    words = row(text, label).split()
    at = words.index(label)
    return words[at + 1:at + 1 + n]


def test_a_frame_in_80x24_shows_what_the_telemetry_said():
    text = frame(feed(board()))
    for shown in ("L_c 400 ms", "L_f 400 ms", "healthy", "RUNNING", "+1.25", "-0.05", "+2.50",
                  "2747289281/2747289282", "250/100/250/399", "275", "RUNNING, 0 early",
                  "ctl 127.0.0.1:54321"):
        assert shown in text, shown
    assert 990 <= float(row(text, "master").split()[3]) <= 1010


def test_each_process_shows_the_loop_it_said_it_runs():
    b = feed(board())
    assert row(frame(b), "master").split()[2] == "—"  # not said yet
    b.loops = {"master": "compiled", "slave": 'Python: run.loop = "python"', "netem": "compiled"}
    text = frame(b)
    assert [row(text, name).split()[2] for name in ("master", "slave", "netem")] == ["compiled", "Python", "compiled"]


def test_the_angles_share_one_labelled_scale_over_seconds():
    text = frame(feed(board(), r=lambda t: 1.0, act=lambda t: -1.0))
    assert "-1.00 … +1.00, last 8 s" in text
    r_trend = after(text, "r")[1]
    act_trend = after(text, "θ_act")[1]
    assert set(r_trend) == {SPARK[-1]} and set(act_trend) == {SPARK[0]}  # +1 high, -1 low
    assert len(act_trend) >= 20
    wide = frame(feed(board(), r=lambda t: 1.0, act=lambda t: -1.0), width=160)
    assert len(after(wide, "θ_act")[1]) > 2 * len(act_trend) and "last 8 s" not in wide


def test_a_small_drift_is_not_blown_up_to_the_full_height():
    text = frame(feed(board(), r=lambda t: 0.5, act=lambda t: 0.5 + 0.003 * t / 12))
    assert set(after(text, "θ_act")[1]) <= set(SPARK[2:6])


def test_the_live_errors_pair_the_slave_with_the_master_l_c_before():
    # theta_act(k) - theta_ideal(k - L_c): an ideal loop 0.25 rad below r.
    text = frame(feed(board(), r=lambda t: 1.0, act=lambda t: 1.0, ideal=lambda t: 0.75))
    assert after(text, "transp.") == ["+2.5e-01", "2.5e-01"]
    assert after(text, "tracking") == ["+0.0e+00", "0.0e+00"]
    assert after(text, "r(k−L_c)", 1) == ["+1.000"]


def test_loss_is_shown_for_the_last_second_apart_from_the_total():
    b = feed(board(), seconds=20.0, lost_share=lambda t: 0.95 if t > 17 else 0.0)
    loss = after(frame(b), "m→s", 2)[1]
    last, total = loss.split("/")
    assert int(last) >= 90 and int(total) < 30


def test_a_warning_state_stands_out_and_says_why():
    b = feed(board(), state="SAFE_HOLD")
    plain = frame(b)
    assert "⚠ slave SAFE_HOLD" in plain
    coloured = frame(b, styles=True)
    assert "\x1b[1;31m" in coloured  # bold red, on the status line and the state
    assert "WARNING: slave SAFE_HOLD" in plain_line(b, now=b.elapsed_s)


def test_a_silent_netem_is_reported():
    b = feed(board(), seconds=4.0)
    feed(b, seconds=4.0, start=4.0, netem=False)
    text = frame(b)
    assert "netem silent for" in text and "SILENT" in row(text, "netem")


def test_before_any_telemetry_every_value_is_one_kind_of_dash():
    b = board()
    text = frame(b, now=0.0)
    assert "starting" in text and "—" in text and " - " not in text
    assert "r=—" in plain_line(b, now=0.0) and "=-" not in plain_line(b, now=0.0)
