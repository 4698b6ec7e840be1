"""MAVLink 2 over UDP: connection strings, signing, heartbeat tracking, commands, TIMESYNC.

Connection strings follow pymavlink's style:

* ``udpin:HOST:PORT``  bind HOST:PORT; reply to the source of the latest packet
  (``lock_peer=True``: of the first valid one, as PX4 does).
* ``udpout:HOST:PORT`` bind an ephemeral port; send to HOST:PORT.
* ``udp:HOST:PORT`` is ``udpin``.

:class:`MavUdp` is used on both sides: the companion connects with
``udpin:0.0.0.0:14540``; the vehicle shim binds 14580 and starts sending to
127.0.0.1:14540 (``initial_peer``). Each datagram is parsed on its own (a
truncated datagram cannot swallow the next one); bad data is counted, never raised.

Budgets: at most ``MAX_MESSAGES_PER_DATAGRAM`` messages are parsed from one datagram (the
rest is dropped unparsed and counted, ``over_budget``), and one :meth:`MavUdp.poll` reads at
most ``MAX_DATAGRAMS_PER_POLL`` datagrams and parses at most ``MAX_MESSAGES_PER_POLL``
messages (the rest waits in the socket for the next poll, ``poll_budget_hits``), so a flood
of large datagrams packed with messages cannot starve the caller's loop.

Vehicle lock (``vehicle_lock``, the companion's side): only one peer is listened to, the
first that sends a HEARTBEAT from the expected system id, or a fixed address; datagrams from
anyone else are dropped unparsed and counted (``foreign``). A vehicle that moves (a new port
after a restart) is re-acquired only after the old peer has been silent for ``silence_s``.

Clocks: this module never decides what time it is; callers pass their clock
(the vehicle clock on the vehicle, a monotonic clock on the companion).
"""

from __future__ import annotations

import hashlib
import math
import select
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge import px4
from mavlink_bridge.messages import CommandAck, Heartbeat, decode_state

MAX_DATAGRAM = 65535
#: Messages parsed from one datagram at most (pymavlink senders put one in each; a
#: MAVLink router may batch a few). The rest of the datagram is dropped, counted.
MAX_MESSAGES_PER_DATAGRAM = 32
#: Bytes of one datagram looked at at most: that many largest MAVLink 2 packets (280 B,
#: signed). Junk between packets is scanned byte by byte in Python, so this bounds it.
MAX_BYTES_PER_DATAGRAM = MAX_MESSAGES_PER_DATAGRAM * 280
#: Datagrams read, and messages parsed, by one poll at most (a 30 Hz frame's worth of
#: normal telemetry is ~15 datagrams); the rest waits in the socket for the next poll.
MAX_DATAGRAMS_PER_POLL = 256
MAX_MESSAGES_PER_POLL = 512
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamp origin
_SIGNING_TICKS_PER_S = 100_000  # 10 µs units
#: the latest signing timestamp a closed link of this process reached. pymavlink adds one
#: tick a signed packet, so a burst faster than one a tick runs the counter ahead of the
#: wall clock; a link opened again in the same process (a warm flight worker's next
#: flight) starts past it, or its first packets would repeat stamps the peer has seen
_closed_signing_timestamp = 0


class ConnectionStringError(ValueError):
    """A connection string that is not ``udpin:HOST:PORT`` / ``udpout:HOST:PORT``."""


class SigningKeyError(ValueError):
    """A signing key file that does not hold a 32-byte key."""


@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed connection string: mode 'udpin' or 'udpout', host, port."""

    mode: str
    host: str
    port: int


def parse_connection(conn: str) -> ConnectionSpec:
    """'udpin:0.0.0.0:14540' -> ConnectionSpec; raises ConnectionStringError."""
    parts = conn.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "udp"):
        raise ConnectionStringError(
            f"connection {conn!r}: expected udpin:HOST:PORT or udpout:HOST:PORT"
        )
    mode, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise ConnectionStringError(f"connection {conn!r}: port {port_s!r} not a number") from None
    if not 0 <= port <= 65535 or (mode == "udpout" and port == 0):
        raise ConnectionStringError(f"connection {conn!r}: port {port} out of range")
    return ConnectionSpec("udpin" if mode == "udp" else mode, host, port)


def parse_host_port(s: str) -> tuple[str, int]:
    """'127.0.0.1:14540' -> ('127.0.0.1', 14540); raises ValueError naming the input."""
    host, sep, port_s = s.rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 0 < int(port_s) <= 65535:
        raise ValueError(f"expected HOST:PORT, got {s!r}")
    return host, int(port_s)


# ---- signing -------------------------------------------------------------------


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key: a file holding 64 hex digits (whitespace ignored)
    or exactly 32 raw bytes. Returns the 32-byte secret; raises SigningKeyError."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise SigningKeyError(f"signing key {p}: {e.strerror}") from None
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise SigningKeyError(f"signing key {p}: need 64 hex digits or 32 raw bytes, got {len(raw)} B")


def signing_timestamp_now() -> int:
    """MAVLink 2 signing timestamp (10 µs since 2015-01-01) from the wall clock; the
    signing protocol needs a monotonic-across-restarts counter, not vehicle time."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * _SIGNING_TICKS_PER_S)


@dataclass(frozen=True)
class SigningConfig:
    """Sign outgoing messages with ``key`` and accept only signed incoming ones
    (except message ids in ``allow_unsigned``, e.g. RADIO_STATUS)."""

    key: bytes
    link_id: int = 0
    allow_unsigned: frozenset[int] = frozenset()


# ---- the UDP endpoint ------------------------------------------------------------


@dataclass
class LinkStats:
    """Counters of one endpoint: datagrams in, messages in/out, what was dropped."""

    datagrams_in: int = 0
    messages_in: int = 0
    messages_out: int = 0
    bad_data: int = 0
    truncated: int = 0
    unknown: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    send_errors: int = 0
    #: datagrams that gave no valid message (whatever the reason)
    datagrams_dropped: int = 0
    #: datagrams with more than MAX_MESSAGES_PER_DATAGRAM messages: the rest dropped
    over_budget: int = 0
    #: polls that stopped at MAX_DATAGRAMS_PER_POLL / MAX_MESSAGES_PER_POLL
    poll_budget_hits: int = 0
    #: datagrams from a sender other than the locked vehicle, dropped unparsed
    foreign: int = 0
    #: times the vehicle lock moved to a new address (after the old peer fell silent)
    peer_changes: int = 0

    def drops(self) -> dict[str, int]:
        """The drop counters by reason (for logs)."""
        return {k: int(getattr(self, k)) for k in LINK_DROP_REASONS}


#: The drop counters of :class:`LinkStats`, in the order logs print them.
LINK_DROP_REASONS = (
    "datagrams_dropped",
    "bad_data",
    "truncated",
    "unknown",
    "unsigned_rejected",
    "bad_signature",
    "over_budget",
    "foreign",
)


@dataclass(frozen=True)
class VehicleLock:
    """Whom a companion's link listens to: the first peer that sends a HEARTBEAT from
    ``system`` (and ``component``, None = any), or only ``address`` (host, port) if given.
    ``silence_s``: how long (s, the link's clock) the locked peer must have been silent
    before another address may take its place (the companion's link-loss time)."""

    system: int = 1
    component: int | None = 1
    address: tuple[str, int] | None = None
    silence_s: float = 3.0


class _VerifyFirstMAVLink(mavlink2.MAVLink):
    """pymavlink's parser, but a signed packet's HMAC is checked *before* its timestamp
    updates the stream's replay counter. (pymavlink 2.4.50 updates the counter first,
    so one forged packet with a future timestamp would lock out the real sender.)"""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        key = self.signing.secret_key
        if key is None or len(msgbuf) < 13:
            return False
        if hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


class _Sink:
    """File-like object pymavlink writes packed bytes into."""

    def __init__(self) -> None:
        self.buf = b""

    def write(self, b: bytes) -> None:
        self.buf = bytes(b)


class MavUdp:
    """One MAVLink 2 UDP link.

    conn: connection string (module doc). source_system/source_component: our ids.
    initial_peer: (host, port) to send to before anything is received (udpin).
    lock_peer: udpin only; keep the first valid sender as the peer (PX4 behaviour).
    signing: optional SigningConfig.
    vehicle_lock: optional :class:`VehicleLock` (module doc): listen to one vehicle only.
    clock: monotonic seconds, for the vehicle lock's silence time.
    """

    def __init__(
        self,
        conn: str,
        *,
        source_system: int,
        source_component: int,
        initial_peer: tuple[str, int] | None = None,
        lock_peer: bool = False,
        signing: SigningConfig | None = None,
        vehicle_lock: VehicleLock | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.spec = parse_connection(conn)
        self.vehicle_lock = vehicle_lock
        self._clock = clock
        #: the address the vehicle lock holds (None: not locked yet) and when it last sent
        self.vehicle_address: tuple[str, int] | None = None
        self._vehicle_rx_s = -math.inf
        if vehicle_lock is not None and vehicle_lock.address is not None:
            host, port = vehicle_lock.address
            self.vehicle_address = (socket.gethostbyname(host), int(port))
            initial_peer = self.vehicle_address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self.spec.mode == "udpin":
            self.sock.bind((self.spec.host, self.spec.port))
            self.peer = initial_peer
        else:
            self.sock.bind(("127.0.0.1" if self.spec.host.startswith("127.") else "", 0))
            self.peer = (self.spec.host, self.spec.port)
        self.sock.setblocking(False)
        self.lock_peer = lock_peer and self.spec.mode == "udpin"
        self._peer_locked = False
        self._sink = _Sink()
        self.mav = _VerifyFirstMAVLink(
            self._sink, srcSystem=source_system, srcComponent=source_component
        )
        self.mav.robust_parsing = True
        self.stats = LinkStats()
        self.signing = signing
        if signing is not None:
            self._setup_signing(signing)

    # -- identity / addresses
    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) this link is bound to."""
        return self.sock.getsockname()

    def fileno(self) -> int:
        """Socket file descriptor (for select)."""
        return self.sock.fileno()

    def close(self) -> None:
        """Close the socket (a signing link's timestamp is kept for the next link)."""
        global _closed_signing_timestamp
        if self.mav.signing.sign_outgoing:
            _closed_signing_timestamp = max(_closed_signing_timestamp, self.mav.signing.timestamp)
        self.sock.close()

    def _setup_signing(self, cfg: SigningConfig) -> None:
        if len(cfg.key) != 32:
            raise SigningKeyError(f"signing key must be 32 bytes, got {len(cfg.key)}")
        s = self.mav.signing
        s.secret_key = cfg.key
        s.sign_outgoing = True
        s.link_id = cfg.link_id
        s.timestamp = max(signing_timestamp_now(), _closed_signing_timestamp)

        def allow(_mav, msg_id: int) -> bool:
            return msg_id in cfg.allow_unsigned

        s.allow_unsigned_callback = allow

    # -- sending
    def pack(self, msg) -> bytes:
        """Pack ``msg`` with our ids, sequence and (if configured) signature."""
        self.mav.send(msg)
        return self._sink.buf

    def send(self, msg) -> bool:
        """Send ``msg`` to the peer; False (and counted) if there is no peer or the send
        failed (e.g. ICMP port unreachable from an earlier datagram)."""
        if self.peer is None:
            return False
        data = self.pack(msg)
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            self.stats.send_errors += 1
            return False
        self.stats.messages_out += 1
        return True

    # -- receiving
    def _reset_parser(self) -> None:
        # pymavlink keeps partial packets across calls; a UDP datagram is self-contained.
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def parse_datagram(self, data: bytes, addr: tuple[str, int] | None = None) -> list:
        """Parse one datagram -> list of valid messages (at most MAX_MESSAGES_PER_DATAGRAM);
        bad data counted and dropped; with a vehicle lock, a datagram from anyone but the
        vehicle is dropped unparsed (``foreign``)."""
        self.stats.datagrams_in += 1
        lock = self.vehicle_lock
        now = self._clock() if lock is not None else 0.0
        if lock is not None and addr is not None and self.vehicle_address is not None:
            if addr != self.vehicle_address and (
                lock.address is not None or now - self._vehicle_rx_s < lock.silence_s
            ):
                self.stats.foreign += 1
                self.stats.datagrams_dropped += 1
                return []
        out = self._parse(data)
        if lock is not None and addr is not None and addr != self.vehicle_address:
            # not locked yet, or the vehicle has been silent: a HEARTBEAT from the expected
            # system takes the lock; anything else from this sender is ignored
            if not any(self._is_vehicle_heartbeat(m, lock) for m in out):
                self.stats.foreign += 1
                self.stats.datagrams_dropped += 1 if out else 0
                return []
            if self.vehicle_address is not None:
                self.stats.peer_changes += 1
            self.vehicle_address = self.peer = addr
        if lock is not None and out:
            self._vehicle_rx_s = now
        if out and addr is not None and self.spec.mode == "udpin" and lock is None:
            if not (self.lock_peer and self._peer_locked):
                self.peer = addr
                self._peer_locked = True
        self.stats.messages_in += len(out)
        return out

    @staticmethod
    def _is_vehicle_heartbeat(m, lock: VehicleLock) -> bool:
        return (
            m.get_type() == "HEARTBEAT"
            and m.get_srcSystem() == lock.system
            and (lock.component is None or m.get_srcComponent() == lock.component)
        )

    def _parse(self, data: bytes) -> list:
        """The valid messages of one datagram, at most MAX_MESSAGES_PER_DATAGRAM."""
        self._reset_parser()
        cut = len(data) > MAX_BYTES_PER_DATAGRAM
        if cut:
            data = data[:MAX_BYTES_PER_DATAGRAM]
        out = []
        before_reject = self.mav.signing.reject_count
        before_bad = self.mav.signing.badsig_count
        try:
            m = self.mav.parse_char(data)
            n = 0
            while m is not None:
                n += 1
                if isinstance(m, mavlink2.MAVLink_bad_data):
                    self.stats.bad_data += 1
                elif isinstance(m, mavlink2.MAVLink_unknown):
                    # an id outside the dialect: its CRC cannot be checked, so it is dropped
                    self.stats.unknown += 1
                else:
                    out.append(m)
                if n >= MAX_MESSAGES_PER_DATAGRAM:
                    cut = cut or self.mav.buf_len() > 0
                    self._reset_parser()
                    break
                m = self.mav.parse_char(b"")
        except Exception:  # a parser bug must not kill the link
            self.stats.bad_data += 1
        if cut:
            self.stats.over_budget += 1  # the rest of the datagram is dropped unparsed
        elif self.mav.buf_len() > 0:
            self.stats.truncated += 1  # an incomplete packet: dropped with the datagram
        self._reset_parser()
        if self.signing is not None:
            self.stats.bad_signature += self.mav.signing.badsig_count - before_bad
            self.stats.unsigned_rejected += (self.mav.signing.reject_count - before_reject) - (
                self.mav.signing.badsig_count - before_bad
            )
        if not out:
            self.stats.datagrams_dropped += 1
        return out

    def recv_datagram(self) -> tuple[bytes, tuple[str, int]] | None:
        """One pending datagram (non-blocking) or None."""
        for _ in range(8):
            try:
                return self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                # Linux reports ICMP port-unreachable for an earlier send here; the
                # error is cleared by reporting it, so read on
                self.stats.send_errors += 1
                continue
            except OSError:
                return None
        return None

    def poll(self) -> list:
        """The messages of the datagrams pending now (non-blocking), within the per-poll
        budget (module doc): what is over it stays queued for the next poll."""
        out: list = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            if len(out) >= MAX_MESSAGES_PER_POLL:
                break
            d = self.recv_datagram()
            if d is None:
                return out
            out.extend(self.parse_datagram(*d))
        self.stats.poll_budget_hits += 1
        return out

    def recv(self, timeout_s: float) -> list:
        """Wait up to timeout_s (wall clock) for at least one datagram; its messages
        (possibly an empty list if it was bad or the wait timed out)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            msgs = self.poll()
            if msgs:
                return msgs
            left = deadline - time.monotonic()
            if left <= 0:
                return []
            select.select([self.sock], [], [], left)

    def recv_match(
        self,
        types: str | tuple[str, ...],
        timeout_s: float,
        condition: Callable[[object], bool] | None = None,
        on_other: Callable[[object], None] | None = None,
    ):
        """Wait up to timeout_s for a message of ``types`` (and ``condition``); other
        messages go to ``on_other``. Returns the message or None."""
        types = (types,) if isinstance(types, str) else types
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            for m in self.recv(left):
                if m.get_type() in types and (condition is None or condition(m)):
                    return m
                if on_other is not None:
                    on_other(m)


# ---- heartbeat / link-loss tracking --------------------------------------------------


@dataclass
class LinkMonitor:
    """Tracks the peer's heartbeat. ``timeout_s``: link lost after this long without one
    (MAVSDK uses 3 s). Times are whatever clock the caller passes, in s."""

    timeout_s: float = 3.0
    system: int | None = None  # only heartbeats from this system (None = any)
    last: Heartbeat | None = None
    last_time_s: float = -math.inf
    count: int = 0

    def on_message(self, msg, now_s: float) -> None:
        """Feed every received message; heartbeats update the state."""
        if msg.get_type() != "HEARTBEAT":
            return
        hb = decode_state(msg)
        assert isinstance(hb, Heartbeat)
        if self.system is not None and hb.system != self.system:
            return
        self.last, self.last_time_s = hb, now_s
        self.count += 1

    def alive(self, now_s: float) -> bool:
        """True if a heartbeat arrived within timeout_s."""
        return now_s - self.last_time_s <= self.timeout_s


# ---- commands with ack, retry and timeout --------------------------------------------


class CommandTimeout(TimeoutError):
    """No COMMAND_ACK after all retries."""


@dataclass
class CommandClient:
    """COMMAND_LONG sender for one target. ``on_other`` receives every non-ack message
    seen while waiting (so state messages are not lost)."""

    link: MavUdp
    target_system: int = 1
    target_component: int = 1
    timeout_s: float = 0.5
    retries: int = 3
    on_other: Callable[[object], None] | None = None
    acks: list = field(default_factory=list)

    def command_long(self, command: int, *params: float) -> CommandAck:
        """Send COMMAND_LONG (params 1..7, missing ones 0), resend with confirmation+1 on
        timeout; return the ack. Raises CommandTimeout. IN_PROGRESS acks keep waiting."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        for confirmation in range(self.retries + 1):
            msg = mavlink2.MAVLink_command_long_message(
                self.target_system, self.target_component, command, confirmation, *p
            )
            self.link.send(msg)
            deadline = time.monotonic() + self.timeout_s
            while (left := deadline - time.monotonic()) > 0:
                m = self.link.recv_match(
                    "COMMAND_ACK", left, lambda a: a.command == command, self.on_other
                )
                if m is None:
                    break
                ack = CommandAck(m.command, m.result)
                if ack.result == px4.MAV_RESULT_IN_PROGRESS:
                    deadline = time.monotonic() + self.timeout_s
                    continue
                self.acks.append(ack)
                return ack
        raise CommandTimeout(
            f"no COMMAND_ACK for command {command} after {self.retries + 1} tries "
            f"of {self.timeout_s:g} s"
        )

    def arm(self, force: bool = False) -> CommandAck:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=1 (param2=21196 forces)."""
        return self.command_long(
            px4.MAV_CMD_COMPONENT_ARM_DISARM, 1, px4.ARM_FORCE_MAGIC if force else 0
        )

    def disarm(self, force: bool = False) -> CommandAck:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=0."""
        return self.command_long(
            px4.MAV_CMD_COMPONENT_ARM_DISARM, 0, px4.ARM_FORCE_MAGIC if force else 0
        )

    def set_mode(self, mode: px4.Px4Mode) -> CommandAck:
        """MAV_CMD_DO_SET_MODE with base mode CUSTOM_MODE_ENABLED, main, sub."""
        return self.command_long(
            px4.MAV_CMD_DO_SET_MODE,
            px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            mode.main_mode,
            mode.sub_mode,
        )

    def start_offboard(self) -> CommandAck:
        """Switch to OFFBOARD (stream setpoints first or PX4 answers TEMPORARILY_REJECTED)."""
        return self.set_mode(px4.OFFBOARD)

    def hold(self) -> CommandAck:
        """Switch to Hold (PX4's AUTO.LOITER)."""
        return self.set_mode(px4.AUTO_LOITER)


def wait_heartbeat(
    link: MavUdp, timeout_s: float, system: int | None = None, on_other=None
) -> Heartbeat | None:
    """Wait up to timeout_s for a HEARTBEAT (from ``system`` if given) -> Heartbeat|None."""
    m = link.recv_match(
        "HEARTBEAT",
        timeout_s,
        (lambda h: h.get_srcSystem() == system) if system is not None else None,
        on_other,
    )
    if m is None:
        return None
    hb = decode_state(m)
    assert isinstance(hb, Heartbeat)
    return hb


def heartbeat_msg(
    mav_type: int, autopilot: int, base_mode: int = 0, custom_mode: int = 0, system_status: int = 0
) -> mavlink2.MAVLink_heartbeat_message:
    """A HEARTBEAT message (companion: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID)."""
    return mavlink2.MAVLink_heartbeat_message(
        mav_type, autopilot, base_mode, custom_mode, system_status, 3
    )


# ---- TIMESYNC -------------------------------------------------------------------------


def timesync_reply(msg, now_ns: int):
    """Responder role: for a TIMESYNC request (tc1 == 0) the answer with tc1 = our time
    (ns) and ts1 echoed; None for anything else. At boot (now_ns = 0) tc1 is 1 ns, since
    tc1 = 0 would read as another request."""
    if msg.get_type() != "TIMESYNC" or msg.tc1 != 0:
        return None
    return mavlink2.MAVLink_timesync_message(max(1, int(now_ns)), int(msg.ts1))


@dataclass
class TimesyncEstimator:
    """Requester role: estimates offset_ns = remote clock - local clock.

    Send :meth:`request` periodically, feed replies to :meth:`on_message`. Each sample
    assumes a symmetric path: offset = tc1 - (ts1 + now)/2; samples with a round trip
    over ``max_rtt_ns`` are dropped; the estimate is an exponential average (``alpha``).
    """

    max_rtt_ns: int = 50_000_000
    alpha: float = 0.2
    offset_ns: float | None = None
    last_rtt_ns: int | None = None
    samples: int = 0

    def request(self, now_ns: int) -> mavlink2.MAVLink_timesync_message:
        """A TIMESYNC request stamped with our time (ns)."""
        return mavlink2.MAVLink_timesync_message(0, int(now_ns))

    def on_message(self, msg, now_ns: int) -> bool:
        """Use a TIMESYNC reply (tc1 != 0); True if it updated the estimate."""
        if msg.get_type() != "TIMESYNC" or msg.tc1 == 0:
            return False
        rtt = int(now_ns) - int(msg.ts1)
        if rtt < 0 or rtt > self.max_rtt_ns:
            return False
        sample = int(msg.tc1) - (int(msg.ts1) + int(now_ns)) / 2.0
        self.offset_ns = (
            sample
            if self.offset_ns is None
            else (1 - self.alpha) * self.offset_ns + self.alpha * sample
        )
        self.last_rtt_ns = rtt
        self.samples += 1
        return True

    def remote_ns(self, local_ns: int) -> float:
        """Our time -> the remote's clock (ns). Raises RuntimeError before any sample."""
        if self.offset_ns is None:
            raise RuntimeError("no TIMESYNC reply yet")
        return local_ns + self.offset_ns
