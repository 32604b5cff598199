"""The operator's input device: the axis mapping (telemu/operator_device.py), its config, the
command line's refusals, the keyboard taking over, and a virtual joystick end to end where the
machine has uinput."""

import json
import os
import subprocess
import sys
import time

import pytest

from telemu.common.schema import ConfigError
from telemu.config import load_config
from telemu.operator_device import EV_ABS, EV_SYN, SYN_DROPPED, AxisReference, OperatorDevice

STICK = OperatorDevice(device="/dev/input/event0", range_rad=(-1.0, 1.0), dead_band=0.1, rate_limit_rad_s=2.0)
LO, HI = -32768, 32767


def axis(config=STICK, start=0.0):
    return AxisReference(config, LO, HI, start)


def moved_to(value, config=STICK):
    a = axis(config)
    a.feed([(EV_ABS, 0, value)])
    return a.target


def test_the_axis_ends_are_the_range_and_its_centre_the_middle():
    assert moved_to(HI) == pytest.approx(1.0) and moved_to(LO) == pytest.approx(-1.0)
    assert moved_to(0) == 0.0 and moved_to(3000) == 0.0  # within the 10 % dead band
    just_past = moved_to(round(0.2 * 32767.5))  # x = 0.2: 0.1 past the band, of 0.9 left
    assert just_past == pytest.approx((0.2 - 0.1) / 0.9, abs=1e-4)
    shifted = OperatorDevice(device="/dev/x", range_rad=(0.0, 2.0), dead_band=0.0, invert=True)
    assert moved_to(HI, shifted) == pytest.approx(0.0) and moved_to(LO, shifted) == pytest.approx(2.0)


def test_r_follows_the_axis_at_the_rate_limit():
    a = axis()
    a.r(0.0)
    a.feed([(EV_ABS, 0, HI)])
    assert a.r(0.1) == pytest.approx(0.2)  # 2 rad/s for 0.1 s
    assert a.r(0.3) == pytest.approx(0.6)
    assert a.r(5.0) == pytest.approx(1.0)  # and no further
    a.feed([(EV_ABS, 0, LO)])
    assert a.r(5.5) == pytest.approx(0.0)
    a.resume(0.8, 6.0)  # the keyboard left r at 0.8: on from there, still at the limit
    assert a.r(6.1) == pytest.approx(0.6)


def test_values_out_of_range_other_events_and_the_kernels_drops_are_counted():
    a = axis()
    a.feed([(EV_ABS, 0, 10**9), (EV_ABS, 0, -(10**9)), (EV_ABS, 1, 5), (1, 304, 1), (EV_SYN, 0, 0),
            (EV_SYN, SYN_DROPPED, 0)])
    assert a.target == pytest.approx(-1.0)  # clamped, not wrapped or extrapolated
    assert a.counts() == {"events": 6, "out_of_range": 2, "ignored": 3, "dropped_by_kernel": 1}
    assert AxisReference(STICK, 0, 1).rad(1) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="spans"):
        AxisReference(STICK, 5, 5)


@pytest.mark.parametrize("override, key", [
    ("operator={device=''}", "operator.device"),
    ("operator={device='/dev/input/event3', axis='ABS_NOPE'}", "operator.axis"),
    ("operator={device='/dev/input/event3', range_rad=[1.0, -1.0]}", "operator.range_rad"),
    ("operator={device='/dev/input/event3', range_rad=[0.0, 1e9]}", "operator.range_rad"),
    ("operator={device='/dev/input/event3', dead_band=1.5}", "operator.dead_band"),
    ("operator={device='/dev/input/event3', rate_limit_rad_s=nan}", "operator.rate_limit_rad_s"),
    ("operator={device='/dev/input/event3', flavour=1}", "operator.flavour"),
])
def test_a_bad_operator_table_names_its_key(override, key):
    with pytest.raises(ConfigError) as info:
        load_config("paper-asp-noload", [override])
    assert info.value.key == key


@pytest.mark.parametrize("device, says", [("/nonexistent/event9", "No such file"),
                                          ("/dev/null", "cannot open /dev/null")])
def test_telemu_run_refuses_a_device_it_cannot_read_in_one_line_and_writes_nothing(tmp_path, device, says):
    pytest.importorskip("evdev")
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "telemu", "run", "--headless", "--duration", "1", "--out", str(out),
                           "--set", f"operator={{device='{device}'}}"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert "operator.device" in done.stderr and says in done.stderr
    assert not out.exists()


class FedDevice:
    """A device whose events the test hands in (this machine has no input device): the real
    AxisReference behind DeviceInput's `axis`, `lost` and `r()`."""

    def __init__(self):
        self.axis = axis()
        self.lost = False
        self.name = "fed ABS_X"

    def r(self):
        return self.axis.output if self.lost else self.axis.r(time.monotonic())


def test_the_keyboard_takes_over_from_the_device_with_k_and_hands_back(tmp_path):
    import socket

    from telemu.dashboard import Board
    from telemu.keyboard import Keyboard
    from telemu.master.operator import OperatorCommands

    master = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    master.bind(("127.0.0.1", 0))
    master.settimeout(5)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    board, device = Board("t", "asp", 10.0), FedDevice()
    keyboard = Keyboard(board, sender, master.getsockname(), lambda why: None, device=device)
    commands = OperatorCommands()

    def sent():
        keyboard.resend()
        return commands.decode(master.recv(256))

    device.axis.feed([(EV_ABS, 0, HI)])
    device.axis.resume(0.4, time.monotonic())
    assert 0.4 <= sent() <= 1.0 and board.source == "device"
    keyboard.press("k")  # the keyboard takes r over where the master has it
    assert commands.decode(master.recv(256)) == "hold" and board.source == "keyboard"
    board.processes["master"] = {"operator": 0.5}
    keyboard.press("+")
    assert commands.decode(master.recv(256)) == pytest.approx(0.6)
    keyboard.press("k")  # back to the device, from 0.6, at its rate limit
    back = commands.decode(master.recv(256))
    assert back == pytest.approx(0.6, abs=0.05) and board.source == "device"
    device.lost = True
    assert sent() == device.axis.output and board.source == "device lost, held"


def uinput_or_skip():
    evdev = pytest.importorskip("evdev")
    if not os.path.exists("/dev/uinput"):
        pytest.skip("this machine has no /dev/uinput (no uinput module): no virtual joystick can be made")
    try:
        return evdev, evdev.UInput({evdev.ecodes.EV_ABS: [(evdev.ecodes.ABS_X, evdev.AbsInfo(0, LO, HI, 0, 0, 0))]},
                                   name="telemu test stick")
    except (OSError, evdev.UInputError) as e:
        pytest.skip(f"uinput refused a virtual joystick here: {e}")


@pytest.mark.realtime
def test_a_virtual_joystick_drives_r_on_the_wire_and_the_slave_follows_until_it_is_unplugged(tmp_path):
    from telemu.common.recording import read_columns

    evdev, stick = uinput_or_skip()
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "telemu", "run", "--headless", "--duration", "8", "--out", str(run),
                             "--set", f"operator={{device='{stick.device.path}', rate_limit_rad_s=2.0}}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (run / "master.csv").exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # until the run has started: its files are made at the epoch
    time.sleep(1.0)
    stick.write(evdev.ecodes.EV_ABS, evdev.ecodes.ABS_X, HI)  # full right: r to 1 rad
    stick.syn()
    time.sleep(3.0)
    stick.close()  # unplugged: r held where it was
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "the operator's device is gone" in stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["operator_device"]["lost"] is True and summary["slave_safe_hold_ticks"] == 0
    m, s = read_columns(run / "master.csv"), read_columns(run / "slave.csv")
    assert max(m["r"]) == pytest.approx(1.0, abs=1e-6) and m["r"][-1] == pytest.approx(1.0, abs=1e-6)
    assert abs(s["theta_act"][-1] - 1.0) < 0.05  # the slave followed, L_c later
