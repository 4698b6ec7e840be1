"""Offboard setpoints over UDP fly the vehicle as commanded (issue 4 acceptance).

A pymavlink client streams acceleration-only or velocity + acceleration setpoints,
stamped on the vehicle clock from its telemetry, switches to OFFBOARD, and after 5 s
of sim time the vehicle must be within 2 m of the commanded double integral.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from mavlink_bridge import px4
from mavlink_bridge.messages import PositionTarget, decode_state, encode_setpoint
from tests.shim_helpers import Client, ServedVehicle, write_scenario

MODEL = "jsbsim"
T_S = 5.0
SPEED = 2.0  # sim runs at twice the wall clock, paced (real-time mode)


def _fly(tmp_path, kind: str, accel, v_start):
    path = write_scenario(tmp_path, model=MODEL, position_m=(0.0, 0.0, -60.0), velocity_m_s=v_start)
    client = Client()
    try:
        with ServedVehicle(path, client, speed=SPEED) as sv:
            assert client.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 5.0)
            lp = decode_state(client.last["LOCAL_POSITION_NED"])
            t0 = lp.time_boot_ms / 1000.0
            v0 = np.array(lp.velocity_ned_m_s)
            a = np.array(accel)
            sent_offboard = False
            t_start = time.monotonic()
            while True:
                lp = decode_state(client.last["LOCAL_POSITION_NED"])
                t = lp.time_boot_ms / 1000.0
                if kind == "accel":
                    sp = PositionTarget(lp.time_boot_ms, accel_m_s2=tuple(a))
                else:
                    v = v0 + a * (t - t0)
                    sp = PositionTarget(lp.time_boot_ms, velocity_m_s=tuple(v), accel_m_s2=tuple(a))
                client.link.send(encode_setpoint(sp))
                client.pump(0.02)
                if not sent_offboard and time.monotonic() - t_start > 0.2:
                    assert client.cmd.start_offboard().result == px4.MAV_RESULT_ACCEPTED
                    sent_offboard = True
                on = [tm for tm, m in sv.shim.mode_log if m == px4.OFFBOARD]
                if on and sv.shim.now_s > on[0] + T_S + 0.1:
                    break
                assert time.monotonic() - t_start < 20.0, "flight did not finish"
            assert sv.error is None
            assert type(sv.server.vehicle).__name__ == (
                "JSBSimVehicle" if MODEL == "jsbsim" else "PointMassVehicle"
            )
            t_on = on[0]
            assert all(m == px4.OFFBOARD for tm, m in sv.shim.mode_log if tm >= t_on)
            tr0, tr1 = sv.truth_at(t_on), sv.truth_at(t_on + T_S)
            T = tr1.time_s - tr0.time_s
            p0 = np.asarray(tr0.position_ned_m)
            if kind == "accel":
                v_on = np.asarray(tr0.velocity_ned_m_s)
            else:
                v_on = v0 + a * (tr0.time_s - t0)  # the commanded velocity at entry
            expected = p0 + v_on * T + 0.5 * a * T * T
            err_v = np.asarray(tr1.position_ned_m) - expected
            err = np.linalg.norm(err_v)
            moved = np.linalg.norm(0.5 * a * T * T)
            # telemetry the client read shows the same flight (the server records a step's
            # truth just after sending its telemetry: wait for the record, a moment at most)
            lp = decode_state(client.last["LOCAL_POSITION_NED"])
            deadline = time.monotonic() + 2.0
            while True:
                match = [t for t in sv.truths if int(t.time_s * 1000) == lp.time_boot_ms]
                if match or time.monotonic() > deadline:
                    break
                time.sleep(0.001)
            (tr,) = match
            assert np.allclose(lp.position_ned_m, tr.position_ned_m, atol=1e-3)
            assert np.allclose(lp.velocity_ned_m_s, tr.velocity_ned_m_s, atol=1e-4)
            return err, moved
    finally:
        client.close()


@pytest.mark.parametrize(
    "kind,accel,v_start",
    [
        ("accel", (0.6, -0.4, 0.0), (4.0, 0.0, 0.0)),
        ("vel_acc", (0.6, 0.5, -0.3), (4.0, 0.0, 0.0)),
    ],
)
def test_offboard_setpoints_fly_the_jsbsim_vehicle_as_commanded(tmp_path, kind, accel, v_start):
    err, moved = _fly(tmp_path, kind, accel, v_start)
    assert moved > 5.0  # the command is a real manoeuvre, not noise
    assert err < 2.0, f"{kind}: {err:.2f} m from the commanded double integral"
