"""Helpers for the shim/serve/MAVLink tests: scenario files, a served vehicle in a
thread, and a pymavlink client on loopback. Everything binds OS-assigned ports on
127.0.0.1 and stops itself."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from pathlib import Path

from mavlink_bridge.link import CommandClient, MavUdp, SigningConfig
from mavlink_bridge.messages import decode_state
from sim.flights.serve import ServeOptions, Server
from sim.scenarios.scenario import load_scenario


def write_scenario(
    tmp_path: Path,
    *,
    model: str = "point_mass",
    airborne: bool = True,
    position_m=(0.0, 0.0, -50.0),
    velocity_m_s=(0.0, 0.0, 0.0),
    lockstep: bool = False,
    latency_s: float = 0.0,
    lockstep_timeout_s: float = 2.0,
    camera_rate_hz: float = 30.0,
    name: str = "shimtest",
    yaw_deg: float = 0.0,
) -> Path:
    """A minimal scenario TOML in tmp_path; returns its path."""
    p = tmp_path / f"{name}.toml"
    p.write_text(
        f"""name = "{name}"
[vehicle]
model = "{model}"
mav_type = "helicopter"
[home]
lat_deg = 32.3589
lon_deg = -84.9485
alt_m = 100.0
[start]
position_m = [{position_m[0]}, {position_m[1]}, {position_m[2]}]
velocity_m_s = [{velocity_m_s[0]}, {velocity_m_s[1]}, {velocity_m_s[2]}]
attitude_deg = [0.0, 0.0, {yaw_deg}]
airborne = {"true" if airborne else "false"}
[camera]
rate_hz = {camera_rate_hz}
[sim]
physics_hz = 120.0
lockstep = {"true" if lockstep else "false"}
latency_s = {latency_s}
lockstep_timeout_s = {lockstep_timeout_s}
"""
    )
    return p


class MessageSink:
    """Collects what an in-process shim sends (its ``send`` target, standing in for a link)."""

    def __init__(self) -> None:
        self.msgs: list = []

    def send(self, msg) -> bool:
        self.msgs.append(msg)
        return True

    def of(self, kind: str, since: int = 0) -> list:
        """The messages of type ``kind`` sent from index ``since`` on."""
        return [m for m in self.msgs[since:] if m.get_type() == kind]


class Client:
    """A companion-side pymavlink client (udpin on an OS-assigned loopback port) that
    records everything it receives: ``log`` of (wall time, message), ``last`` by type."""

    def __init__(self, signing: SigningConfig | None = None, system: int = 1, comp: int = 191):
        self.link = MavUdp(
            "udpin:127.0.0.1:0", source_system=system, source_component=comp, signing=signing
        )
        self.log: list[tuple[float, object]] = []
        self.last: dict[str, object] = {}
        self.counts: dict[str, int] = defaultdict(int)
        self.cmd = CommandClient(self.link, on_other=self.record, timeout_s=0.5, retries=3)

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the client listens on."""
        return self.link.local_address

    def record(self, m) -> None:
        """Store one received message."""
        t = m.get_type()
        self.log.append((time.monotonic(), m))
        self.last[t] = m
        self.counts[t] += 1

    def pump(self, duration_s: float) -> None:
        """Receive and record for duration_s of wall time."""
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            for m in self.link.recv(min(left, 0.05)):
                self.record(m)

    def pump_until(self, cond, timeout_s: float) -> bool:
        """Receive and record until cond() (no argument) holds or timeout_s of wall time
        has passed; returns cond(). A deadline, not a duration: it ends once cond holds."""
        end = time.monotonic() + timeout_s
        while not cond():
            left = end - time.monotonic()
            if left <= 0:
                return bool(cond())
            for m in self.link.recv(min(left, 0.01)):
                self.record(m)
        return True

    def wait_for(self, pred, timeout_s: float):
        """Receive until pred(msg) is true for a new message; returns it or None."""
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            for m in self.link.recv(min(left, 0.05)):
                self.record(m)
                if pred(m):
                    return m
        return None

    def state(self, msg_type: str):
        """Typed state of the newest message of msg_type (or None)."""
        m = self.last.get(msg_type)
        return None if m is None else decode_state(m)

    def close(self) -> None:
        """Close the socket."""
        self.link.close()


class ServedVehicle:
    """A ``Server`` on OS-assigned loopback ports, run in a thread, its offboard link
    aimed at ``client``. Use as a context manager; records truth at every step."""

    def __init__(
        self,
        scenario_path: Path,
        client: Client | None,
        *,
        lockstep: bool = False,
        frame_sink=None,
        with_camera_schedule: bool = False,
        **opts,
    ):
        sc = load_scenario(scenario_path)
        remote = client.address if client is not None else ("127.0.0.1", 9)
        self.options = ServeOptions(
            lockstep=lockstep,
            offboard_bind_port=0,
            offboard_remote=remote,
            gcs_bind_port=opts.pop("gcs_bind_port", None),
            gcs_remote=opts.pop("gcs_remote", ("127.0.0.1", 9)),
            **opts,
        )
        self.lines: list[str] = []
        self.server = Server(sc, self.options, frame_sink=frame_sink, log=self.lines.append)
        self.truths: list = []
        self.server.step_hook = self.truths.append
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.error: BaseException | None = None

    def _run(self) -> None:
        try:
            self.server.run()
        except BaseException as e:  # surfaced by the test through .error
            self.error = e

    def __enter__(self) -> ServedVehicle:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.stop()
        self.thread.join(10.0)
        self.server.close()

    @property
    def shim(self):
        """The running AutopilotShim."""
        return self.server.shim

    @property
    def sim_time_s(self) -> float:
        """Sim time (s) of the newest recorded truth (0 before the first step)."""
        return self.truths[-1].time_s if self.truths else 0.0

    def truth_at(self, t_s: float):
        """The recorded truth closest to sim time t_s."""
        return min(self.truths, key=lambda tr: abs(tr.time_s - t_s))


def _idle(client: Client | None, dt_s: float = 0.01) -> None:
    if client is not None:
        client.pump(dt_s)
    else:
        time.sleep(dt_s)


def wait_sim_time(
    sv: ServedVehicle, client: Client | None, t_s: float, deadline_s: float = 60.0
) -> float:
    """Receive on ``client`` (if any) until the served sim has stepped to sim time t_s (s,
    the truth clock); returns the sim time reached. AssertionError after deadline_s of
    wall time, or at once if the server thread failed. On a busy machine the sim runs
    slower than its real-time multiple: wait on this, never on a wall-clock duration."""
    end = time.monotonic() + deadline_s
    while sv.sim_time_s < t_s:
        assert sv.error is None, f"the server failed: {sv.error!r}"
        assert time.monotonic() < end, (
            f"sim at {sv.sim_time_s:.3f} s, not {t_s:.3f} s, after {deadline_s} s of wall time"
        )
        _idle(client)
    return sv.sim_time_s


def wait_sim_elapsed(
    sv: ServedVehicle, client: Client | None, dt_s: float, deadline_s: float = 60.0
) -> float:
    """wait_sim_time for dt_s (s) of sim time from now; returns the sim time reached."""
    return wait_sim_time(sv, client, sv.sim_time_s + dt_s, deadline_s)


def wait_received(
    sv: ServedVehicle, client: Client | None, n_datagrams: int, deadline_s: float = 10.0
) -> None:
    """Wait until the server's offboard link has read n_datagrams datagrams in all
    (``stats.datagrams_in``) and then stepped twice, so that what they carried has been
    handled (a poll is handled before the step that follows it). AssertionError after
    deadline_s of wall time. Then receives on ``client`` what has already arrived."""
    st = sv.server.offboard.stats
    end = time.monotonic() + deadline_s
    while st.datagrams_in < n_datagrams:
        assert sv.error is None, f"the server failed: {sv.error!r}"
        assert time.monotonic() < end, (
            f"server read {st.datagrams_in} of {n_datagrams} datagrams in {deadline_s} s"
        )
        _idle(client, 0.002)
    n_steps = len(sv.truths) + 2
    while len(sv.truths) < n_steps:
        assert sv.error is None, f"the server failed: {sv.error!r}"
        assert time.monotonic() < end, f"server did not step within {deadline_s} s"
        _idle(client, 0.002)
    if client is not None:  # and take in the answers already sent (STATUSTEXT, ACK)
        for m in client.link.poll():
            client.record(m)


async def first_async(aiter, pred, timeout_s: float):
    """The first item of an async iterator (a MAVSDK telemetry stream) for which pred is
    true, or None if it ends; asyncio.TimeoutError after timeout_s."""
    import asyncio

    async def scan():
        async for x in aiter:
            if pred(x):
                return x
        return None

    return await asyncio.wait_for(scan(), timeout_s)


def free_port(kind: int) -> int:
    """An OS-assigned free port on 127.0.0.1 of socket ``kind`` (SOCK_DGRAM, SOCK_STREAM)."""
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
