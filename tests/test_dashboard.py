"""The dashboard model and renderer, fed telemetry by hand (the live test is in test_realtime)."""

from rich.cells import cell_len

from telemu.dashboard import Board, plain_line
from telemu.launcher import dashboard_text


def feed(board, seconds=2.0):
    for i in range(int(seconds * 15)):
        now = i / 15
        k = int(now * 1000)
        board.update({"p": "master", "k": k, "t": now, "r": 0.5, "theta_hat": 0.4, "u": 1.25,
                      "y_fb": 0.1, "late_p99_us": 42.0, "overruns": 0, "state": "RUNNING",
                      "occupancy": 280, "underruns": 0, "late": 0, "duplicates": 0,
                      "delay_ms": 250.0}, now=now)
        board.update({"p": "slave", "k": k, "t": now, "theta_model": 0.3, "theta_act": 0.29,
                      "u_slv": 1.0, "u_aux": -0.05, "load": 2.5, "late_p99_us": 40.0,
                      "overruns": 1, "state": "SAFE_HOLD", "occupancy": 275, "underruns": 3,
                      "late": 1, "duplicates": 2, "delay_ms": 180.0}, now=now)
    board.update({"p": "netem", "t": seconds, "release_p99_us": 55.0, "early": 0, "links": {
        d: {"seed": 1234 + i, "received": 2000, "lost": 100, "reordered": 1700, "delivered": 1900,
            "min_delay_ms": 100.0, "mean_delay_ms": 250.0, "max_delay_ms": 399.0}
        for i, d in enumerate(("master_to_slave", "slave_to_master"))}}, now=seconds)


def test_a_frame_shows_what_the_telemetry_said():
    board = Board("a title", "asp", 30.0)
    feed(board)
    frame = dashboard_text(board)
    lines = frame.rstrip("\n").splitlines()
    assert len(lines) <= 24 and max(cell_len(l) for l in lines) <= 80
    for text in ("SAFE_HOLD", "RUNNING", "+0.500", "+0.290", "+1.250", "-0.050", "+2.500",
                 "5.0%", "1234", "1235", "250/100/250/399", "275", "early 0"):
        assert text in frame, text
    master_row = next(l for l in lines if l.startswith("│ master"))
    assert 990 <= float(master_row.split()[2]) <= 1010


def test_before_any_telemetry_every_value_is_a_dash_not_a_number():
    frame = dashboard_text(Board("t", "smo", 10.0))
    assert "starting" in frame and "—" in frame
    assert "r=—" in plain_line(Board("t", "smo", 10.0))


def test_junk_telemetry_is_ignored():
    board = Board("t", "asp", 10.0)
    for junk in ({}, {"p": "intruder", "k": 1}, {"p": "master", "event": "ready"}):
        board.update(junk)
    assert board.processes == {}
