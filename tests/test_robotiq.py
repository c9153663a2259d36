"""The Robotiq 2F-85 URCap driver against a fake URCap server on loopback (by protocol, not by mocking the driver)."""

from __future__ import annotations

import socket

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fake_urcap import FakeURCap
from stackgrasp.errors import StackgraspError
from stackgrasp.robot.interfaces import RobotError
from stackgrasp.robot.robotiq import Robotiq2F85, Robotiq2F85Config, URCapClient

FAST = Robotiq2F85Config(move_timeout_s=2.0, activation_timeout_s=2.0, poll_s=0.002)


@pytest.fixture
def fake():
    f = FakeURCap()
    yield f
    f.close()


def _gripper(fake: FakeURCap, **kw) -> Robotiq2F85:
    return Robotiq2F85(URCapClient("127.0.0.1", fake.port, timeout=0.5), FAST, **kw)


def test_activation_resets_then_activates_and_is_skipped_when_active(fake):
    g = _gripper(fake)
    sets = [ln for ln in fake.log if ln.startswith("SET")]
    assert sets[:3] == ["SET ACT 0", "SET ATR 0", "SET ACT 1"]
    assert g.client.get("STA") == 3
    n = len(fake.log)
    g.activate()  # already active: one status read, nothing set
    assert fake.log[n:] == ["GET STA"]


def test_close_on_nothing_and_on_an_object_in_metres(fake):
    g = _gripper(fake)
    assert g.open() == pytest.approx(0.085)
    assert g.close() == pytest.approx(0.0) and not g.holding()  # fully closed (the fake stops at 228 >= pos_closed)
    g.open()
    fake.object_pos = 150  # an object 0.085 * (227 - 150) / 227 m wide
    width = g.close(force=235.0)
    assert width == pytest.approx(0.085 * 77 / 227) and g.holding()
    assert g.width() == pytest.approx(width)
    assert "SET POS 255 SPE 157 FOR 255 GTO 1" in fake.log  # 0.1 m/s of 0.02-0.15 -> 157, 235 N -> 255


def test_open_to_a_width_and_the_registers_of_speed_and_force(fake):
    g = _gripper(fake)
    assert g.open(0.04) == pytest.approx(g.pos_to_width(g.width_to_pos(0.04)))
    assert g.width_to_pos(0.04) == 120
    g.move(100, speed_mps=1.0, force_n=0.0)  # out of range: clamped to the top and bottom
    assert [ln for ln in fake.log if ln.startswith("SET POS")][-1] == "SET POS 100 SPE 255 FOR 0 GTO 1"


@given(width=st.floats(0.0, 0.085))
def test_width_and_register_round_trip_within_one_step(width):
    g = Robotiq2F85.__new__(Robotiq2F85)
    g.config = Robotiq2F85Config()
    assert abs(g.pos_to_width(g.width_to_pos(width)) - width) <= 0.5 * 0.085 / 227 + 1e-12
    assert 0 <= g.width_to_pos(width) <= 227


def test_a_fault_a_silent_server_a_refusal_and_no_server_are_robot_errors(fake):
    g = _gripper(fake)
    fake.fault = 5
    with pytest.raises(RobotError, match="fault FLT 05"):
        g.close()
    fake.fault = 0
    fake.refuse = True
    with pytest.raises(RobotError, match="refused 'SET POS"):
        g.close()
    fake.refuse = False
    fake.mute = True
    with pytest.raises(RobotError, match="no reply to 'GET OBJ' within 0.5 s"):
        g.holding()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there
    with pytest.raises(RobotError, match="cannot connect"):
        URCapClient("127.0.0.1", port, timeout=0.5)


def test_a_move_that_never_ends_times_out(fake):
    g = _gripper(fake)
    fake.travel_s = 1e6  # the fingers crawl
    g.config = Robotiq2F85Config(move_timeout_s=0.1, poll_s=0.002)
    with pytest.raises(RobotError, match="motion to 255 .* not done within 0.1 s"):
        g.close()


def test_bad_ranges_are_refused():
    with pytest.raises(StackgraspError, match="pos_open < pos_closed"):
        Robotiq2F85Config(pos_open=200, pos_closed=100).validate()
    with pytest.raises(StackgraspError, match="force_range_n"):
        Robotiq2F85Config(force_range_n=(50.0, 10.0)).validate()
