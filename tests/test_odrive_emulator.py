"""Emulated ODrive axes stepped by hand (no thread): state machine, timing, watchdog."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest

from modules_hw import imu_can
from modules_hw import odrive as od
from modules_hw.odrive_emulator import AxisMechanics, EmulatorConfig, FirstOrderPlant, OdriveEmulator

DT = 1.0 / 240.0


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"emu-{uuid.uuid4().hex[:8]}"
    host, device = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    yield host, device
    host.shutdown()
    device.shutdown()


def received(bus: can.BusABC) -> list[object]:
    out: list[object] = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(imu_can.decode_imu(msg) if imu_can.is_imu_frame(msg) else od.decode(msg))
    return out


def run(emu: OdriveEmulator, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        emu.step(DT)


def test_feedback_rates_and_units(buses: tuple[can.BusABC, can.BusABC]) -> None:
    host, device = buses
    mech = AxisMechanics(offset=0.5, direction=-1, gear=4.0)
    plant = FirstOrderPlant(1, position=np.array([1.5]))
    emu = OdriveEmulator(device, plant, [(7, mech)], imu_node_id=63)
    run(emu, 1.0)
    frames = received(host)
    enc = [f for f in frames if isinstance(f, od.EncoderEstimates)]
    hb = [f for f in frames if isinstance(f, od.Heartbeat)]
    rates = [f for f in frames if isinstance(f, imu_can.ImuRate)]
    assert 95 <= len(enc) <= 101 and 9 <= len(hb) <= 11 and 95 <= len(rates) <= 101
    # rev = direction * gear * (q - offset) / 2 pi = -4 * 1.0 / 2 pi
    assert enc[-1].pos == pytest.approx(-4.0 / (2 * math.pi), rel=1e-6)
    assert hb[-1] == od.Heartbeat(7, 0, od.AxisState.IDLE)


def test_state_machine_velocity_and_estop(buses: tuple[can.BusABC, can.BusABC]) -> None:
    host, device = buses
    plant = FirstOrderPlant(1)
    emu = OdriveEmulator(device, plant, [(1, AxisMechanics(gear=2.0))])
    host.send(od.encode(od.SetAxisState(1, od.AxisState.CLOSED_LOOP_CONTROL)))
    host.send(od.encode(od.InputVel(1, 1.0, 0.0)))
    run(emu, 0.2)
    assert emu.axes[0].closed_loop and plant.velocity[0] == pytest.approx(0.0)  # still in position mode
    host.send(od.encode(od.SetControllerMode(1, od.ControlMode.VELOCITY_CONTROL, od.InputMode.PASSTHROUGH)))
    host.send(od.encode(od.InputVel(1, 1.0, 0.0)))
    run(emu, 0.2)
    assert plant.velocity[0] == pytest.approx(2 * math.pi / 2.0, rel=1e-3)  # 1 rev/s at the motor, gear 2
    host.send(od.encode(od.Estop(1)))
    run(emu, 0.05)
    assert not emu.axes[0].closed_loop and emu.axes[0].error & od.AxisError.ESTOP_REQUESTED
    host.send(od.encode(od.SetAxisState(1, od.AxisState.CLOSED_LOOP_CONTROL)))
    run(emu, 0.05)
    assert not emu.axes[0].closed_loop  # refused until the error is cleared
    host.send(od.encode(od.ClearErrors(1)))
    host.send(od.encode(od.SetAxisState(1, od.AxisState.CLOSED_LOOP_CONTROL)))
    run(emu, 0.05)
    assert emu.axes[0].closed_loop and emu.axes[0].error == 0


def test_watchdog_in_emulator_time(buses: tuple[can.BusABC, can.BusABC]) -> None:
    host, device = buses
    emu = OdriveEmulator(device, FirstOrderPlant(1), [(2, AxisMechanics())], config=EmulatorConfig(watchdog_timeout_s=0.1))
    host.send(od.encode(od.SetAxisState(2, od.AxisState.CLOSED_LOOP_CONTROL)))
    for _ in range(10):  # fed every 50 ms: stays armed
        run(emu, 0.05)
        host.send(od.encode(od.InputVel(2, 0.0, 0.0)))
    assert emu.axes[0].closed_loop
    run(emu, 0.15)  # silence
    assert not emu.axes[0].closed_loop and emu.axes[0].error & od.AxisError.WATCHDOG_TIMER_EXPIRED
    run(emu, 0.1)  # heartbeats are cyclic: the next one reports it
    hb = [f for f in received(host) if isinstance(f, od.Heartbeat)]
    assert hb[-1].axis_error & od.AxisError.WATCHDOG_TIMER_EXPIRED


def test_bad_and_foreign_frames(buses: tuple[can.BusABC, can.BusABC]) -> None:
    host, device = buses
    emu = OdriveEmulator(device, FirstOrderPlant(1), [(3, AxisMechanics())])
    host.send(can.Message(arbitration_id=3 << 5 | od.Cmd.SET_INPUT_VEL, data=b"\x00\x01", is_extended_id=False))
    host.send(od.encode(od.InputVel(9, 1.0, 0.0)))  # someone else's axis
    run(emu, 0.01)
    assert emu.decode_errors == 1 and emu.axes[0].vel_setpoint == 0.0
