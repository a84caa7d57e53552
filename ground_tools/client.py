"""The one ground side of MAVLink: a pymavlink client on its own UDP socket (optionally
signing), used by ``dfav-gcs`` (``gcs_commands.Link`` wraps it), the demo, benches, soaks,
fuzzing and the tests; plus the take-off helper the integration tests share.

Connection strings as pymavlink's ``mavutil`` (what MAVProxy users type): ``udpout:HOST:PORT``
sends to the daemon's ground link; ``udpin:HOST:PORT`` (or ``udp:``) listens for a daemon
that pushes to us (``dfav-fc run --ground-out``) and answers whoever sent. Host names are
resolved once, at start. The daemon speaks UDP only, so nothing else is accepted.
"""

from __future__ import annotations

import math
import os
import select
import socket
import time
from collections.abc import Callable

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from dfav_fc.adapters.mavlink_link import signing_timestamp_now  # noqa: E402

HOME_ALT_AMSL_M = 488.0


def resolve_udp(host: str, port: int) -> tuple[str, int]:
    """(IPv4 address, port) of ``host`` (a name or an address); ValueError if unknown."""
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"port {port} outside 0-65535")
    try:
        info = socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ValueError(f"cannot resolve {host!r}: {exc.strerror}") from None
    return info[0][4][0], int(port)


def parse_connection(text: str) -> tuple[str, tuple[str, int]]:
    """``udpout:HOST:PORT`` -> ('out', addr); ``udpin:``/``udp:HOST:PORT`` -> ('in', addr)."""
    scheme, _, rest = text.strip().partition(":")
    rest = rest.removeprefix("//")
    host, _, port = rest.rpartition(":")
    kinds = {"udpout": "out", "udpin": "in", "udp": "in"}
    if scheme not in kinds or not host or not port.isdigit():
        raise ValueError(f"connection {text!r}: expected udpout:HOST:PORT (send to the "
                         "daemon's ground link) or udpin:HOST:PORT (listen for a daemon that "
                         "pushes to us); the daemon speaks UDP only")
    return kinds[scheme], resolve_udp(host, int(port))


class _Writer:
    """pymavlink's ``MAVLink.file``: ``mav.*_send`` go out on the client's socket."""

    def __init__(self, client: GroundClient) -> None:
        self.client = client

    def write(self, buf: bytes) -> None:
        self.client.send_raw(bytes(buf))


class GroundClient:
    """A minimal pymavlink ground station on its own UDP socket (optionally signing).

    ``daemon_addr``: where to send (udpout). Without it (``bind``: udpin) the client
    listens and answers the first system that sent it something."""

    def __init__(self, daemon_addr: tuple[str, int] | None, sysid: int = 255,
                 compid: int = 190, signing_key: bytes | None = None, target_system: int = 1,
                 bind: tuple[str, int] | None = None) -> None:
        if daemon_addr is None and bind is None:
            raise ValueError("a ground client needs the daemon's address or one to listen on")
        self.daemon_addr = daemon_addr
        self.target_system = target_system
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if bind is None:
            loopback = daemon_addr[0].startswith("127.")
            bind = ("127.0.0.1" if loopback else "0.0.0.0", 0)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(_Writer(self), srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = 1
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.log: list[mavlink2.MAVLink_message] = []
        self.statustexts: list[str] = []
        self._chunks: dict[int, list[str]] = {}
        self.last: dict[str, mavlink2.MAVLink_message] = {}
        self._last_hb = 0.0

    @classmethod
    def from_connection(cls, text: str, **kw) -> GroundClient:
        """A client for a ``mavutil``-style connection string (see the module doc)."""
        kind, addr = parse_connection(text)
        return cls(addr, **kw) if kind == "out" else cls(None, bind=addr, **kw)

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: mavlink2.MAVLink_message) -> bytes:
        if self.mav.signing.sign_outgoing:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_raw(buf)
        return buf

    def send_raw(self, buf: bytes) -> None:
        if self.daemon_addr is not None:     # udpin: nothing to answer until one spoke
            self.sock.sendto(buf, self.daemon_addr)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                            0, 0, mavlink2.MAV_STATE_ACTIVE))
        self._last_hb = time.monotonic()

    def poll(self, timeout_s: float = 0.0) -> list[mavlink2.MAVLink_message]:
        if time.monotonic() - self._last_hb > 0.5:
            self.heartbeat()
        out = []
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return out
        while True:
            try:
                data, src = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:      # ICMP for an earlier datagram: no daemon yet
                continue
            if self.daemon_addr is None:
                self.daemon_addr = src
            p = self.parser
            p.buf, p.buf_index = bytearray(), 0
            for m in p.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                out.append(m)
                self.last[m.get_type()] = m
                if m.get_type() == "STATUSTEXT":
                    self._statustext(m)
        self.log.extend(out)
        if len(self.log) > 20000:
            del self.log[:10000]
        return out

    def _statustext(self, m: mavlink2.MAVLink_message) -> None:
        """Reassemble chunked STATUSTEXT (id != 0; the last chunk is shorter than 50)."""
        text = m.text if isinstance(m.text, str) else m.text.decode("utf-8", "replace")
        ident = int(getattr(m, "id", 0))
        if ident == 0:
            self.statustexts.append(text)
            return
        parts = self._chunks.setdefault(ident, [])
        parts.append(text)
        if len(text.encode("utf-8")) < 50 or len(parts) >= 8:
            self.statustexts.append("".join(self._chunks.pop(ident)))

    def mark(self) -> int:
        """A position in the STATUSTEXT history, for :meth:`wait_text`'s ``since``."""
        return len(self.statustexts)

    def wait_text(self, fragment: str, timeout_s: float, since: int | None = None) -> str | None:
        """Wait for a (reassembled) STATUSTEXT containing fragment, received after ``since``
        (default: now); None on timeout."""
        t_end = time.monotonic() + timeout_s
        seen = len(self.statustexts) if since is None else since
        while True:
            for text in self.statustexts[seen:]:
                if fragment in text:
                    return text
            seen = len(self.statustexts)
            if time.monotonic() >= t_end:
                return None
            self.poll(0.1)

    def wait_for(self, pred: Callable[[mavlink2.MAVLink_message], bool], timeout_s: float
                 ) -> mavlink2.MAVLink_message | None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for m in self.poll(min(0.1, max(0.0, t_end - time.monotonic()))):
                if pred(m):
                    return m
        return None

    def command_encode(self, command: int, *params: float) -> mavlink2.MAVLink_message:
        p = list(params) + [0.0] * (7 - len(params))
        return self.mav.command_long_encode(self.target_system, 1, command, 0, *p)

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int | None:
        """Send COMMAND_LONG, return its COMMAND_ACK result (None: no ACK)."""
        self.send(self.command_encode(command, *params))
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                            timeout_s)
        return None if ack is None else int(ack.result)

    def wait_position(self, target: tuple[float, float, float], tol_m: float, timeout_s: float,
                      settle_s: float = 0.0) -> tuple[bool, tuple[float, float, float] | None]:
        """Wait until LOCAL_POSITION_NED stays within tol of target for settle_s (wall)."""
        t_end = time.monotonic() + timeout_s
        inside_since = None
        last = None
        while time.monotonic() < t_end:
            for m in self.poll(0.1):
                if m.get_type() != "LOCAL_POSITION_NED":
                    continue
                last = (m.x, m.y, m.z)
                if math.dist(last, target) < tol_m:
                    inside_since = inside_since or time.monotonic()
                    if time.monotonic() - inside_since >= settle_s:
                        return True, last
                else:
                    inside_since = None
        return False, last


# ---------------------------------------------------------------------- processes
def arm_and_take_off(gcs: GroundClient, alt_m: float = 2.5, timeout_s: float = 60.0) -> None:
    """Wait for the daemon's state, arm, take off and wait until it holds at alt_m."""
    if gcs.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", timeout_s) is None:
        raise RuntimeError("no LOCAL_POSITION_NED from the daemon")
    mark = gcs.mark()
    if gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mavlink2.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"arming refused: {gcs.statustexts[-3:]}")
    r = gcs.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                    HOME_ALT_AMSL_M + alt_m)
    if r != mavlink2.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"takeoff refused: {gcs.statustexts[-3:]}")
    if gcs.wait_text("takeoff complete", timeout_s, since=mark) is None:
        raise RuntimeError("takeoff did not complete")


# ---------------------------------------------------------------------- bench
