"""One MAVLink 2 endpoint over UDP: socket, pymavlink encode/decode, signing, counters, logs.

Why this shape: both of the daemon's links (vehicle and ground) need the same hardening, and
none of it belongs in the control code:

* every datagram is parsed on its own (a fresh parser state), so a truncated or garbage
  datagram can never swallow the next one; bad CRC, bad length, bad prefix, unknown ids and
  truncated frames are counted by reason, never raised;
* MAVLink 2 signing (when a key is configured) is verified here, not by pymavlink: pymavlink
  records a stream's timestamp before checking the signature, so one forged packet with a
  future timestamp would lock the real sender out. Here a stream's timestamp only advances
  on a valid signature. Unsigned, badly signed and replayed packets (timestamp not newer than
  the last valid one of that (link id, sysid, compid) stream, or a new stream more than one
  minute older than our clock) are rejected and counted;
* outgoing messages are signed with the same key (timestamp: 10 us units since 2015-01-01);
* the signing timestamps persist (MAVLink 2 signing spec): with a state file, the per-stream
  timestamps and our own are saved every ``SIGNING_SAVE_INTERVAL_S`` and at shutdown, and
  loaded at start, so a restart never accepts a message older than one it had seen. A state
  not saved at a clean shutdown (a crash) is advanced by the save interval on load; the new
  stream rule compares with max(our clock, the newest timestamp ever seen), so a host
  clock that runs behind cannot reopen old timestamps;
* log lines about bad input go through :class:`RateLimitedLog`: the first of each kind at
  once, then at most one summary per interval, so a flood cannot flood the log.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import socket
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

SIGNING_EPOCH_UNIX_S = 1_420_070_400       # 2015-01-01T00:00:00Z
SIGNING_NEW_STREAM_MAX_AGE = 60 * 100_000  # one minute in 10 us units
MAVLINK2_MAGIC = 0xFD
IFLAG_SIGNED = 0x01


SIGNING_SAVE_INTERVAL_S = 10.0            # the state file is rewritten at least this often
SIGNING_STATE_FORMAT = "dfav-signing-state/1"


def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's rule (``MAVProxy/modules/mavproxy_signing.py``, ``passphrase_to_key``):
    key = sha256(passphrase as ASCII). MAVProxy's ``signing setup`` takes the first word
    only, so a passphrase with whitespace or non-ASCII characters could never be typed
    there: refused, rather than a key no other tool reproduces."""
    if not passphrase.isascii() or any(c.isspace() for c in passphrase):
        raise ValueError("a signing passphrase must be one word of ASCII characters (as "
                         "MAVProxy's 'signing setup PASSPHRASE' takes it); use 64 hex digits "
                         "for any other key")
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte key from a file: 64 hex digits, or a passphrase (:func:`passphrase_to_key`)."""
    text = Path(path).read_text(encoding="utf-8").strip()
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    if re.fullmatch(r"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text)
    return passphrase_to_key(text)


def signing_timestamp_now() -> int:
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class SignatureChecker:
    """Verify MAVLink 2 signatures with per-stream replay protection (see module doc)."""

    def __init__(self, key: bytes) -> None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        self.key = bytes(key)
        self.streams: dict[tuple[int, int, int], int] = {}
        self.floor = 0          # newest timestamp ever seen (persisted): our clock's floor

    def local_timestamp(self) -> int:
        """Our notion of now: the clock, never behind a timestamp already seen."""
        return max(signing_timestamp_now(), self.floor)

    def state(self) -> dict:
        return {"streams": [[*k, v] for k, v in sorted(self.streams.items())],
                "floor": max([self.floor, *self.streams.values()])}

    def restore(self, state: dict, advance: int = 0) -> None:
        """Load a saved state; ``advance`` (10 us units) is added after an unclean stop."""
        for link_id, sysid, compid, ts in state.get("streams", []):
            key = (int(link_id), int(sysid), int(compid))
            self.streams[key] = max(self.streams.get(key, 0), int(ts) + advance)
        self.floor = max(self.floor, int(state.get("floor", 0)) + advance)

    def check(self, msgbuf: bytes | bytearray, sysid: int, compid: int) -> str:
        """'' for a valid, fresh signature; else 'unsigned' | 'bad_signature' | 'replay'."""
        if len(msgbuf) < 10 + 2 + 13 or msgbuf[0] != MAVLINK2_MAGIC or \
                not msgbuf[2] & IFLAG_SIGNED:
            return "unsigned"
        link_id = msgbuf[-13]
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        sig = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if sig != bytes(msgbuf[-6:]):
            return "bad_signature"
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is not None and ts <= last:
            return "replay"
        if last is None and ts + SIGNING_NEW_STREAM_MAX_AGE < self.local_timestamp():
            return "replay"
        self.streams[stream] = ts
        return ""


class RateLimitedLog:
    """Log the first event of each kind at once, then one summary per ``interval_s``."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def __call__(self, kind: str, text: str, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        last = self._last.get(kind)
        if last is not None and now - last < self.interval_s:
            self._suppressed[kind] += 1
            return
        n = self._suppressed.pop(kind, 0)
        self._last[kind] = now
        more = f" ({n} more since the last report)" if n else ""
        self.logger.log(level, "%s%s", text, more)


def _bad_data_category(reason: str) -> str:
    low = reason.lower()
    for key, cat in (("crc", "bad_crc"), ("prefix", "bad_prefix"), ("length", "bad_length"),
                     ("signature", "bad_signature"), ("incompat", "bad_incompat_flags"),
                     ("unpack", "bad_payload"), ("instantiate", "bad_payload")):
        if key in low:
            return cat
    return "bad_data"


@dataclass(frozen=True)
class LinkConfig:
    name: str
    bind: tuple[str, int]
    sysid: int = 1
    compid: int = 1
    signing_key: bytes | None = None
    signing_link_id: int = 0
    rcvbuf_bytes: int = 4 << 20
    signing_state_file: str | None = None     # persisted signing timestamps (see module doc)

    def __post_init__(self) -> None:
        if not (1 <= self.sysid <= 255 and 0 <= self.compid <= 255):
            raise ValueError(f"{self.name}: sysid 1..255 and compid 0..255")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"{self.name}: signing key must have 32 bytes")
        if not 0 <= self.signing_link_id <= 255:
            raise ValueError(f"{self.name}: signing link id 0..255")



def open_udp(bind: tuple[str, int], rcvbuf_bytes: int | None = None) -> socket.socket:
    """A non-blocking UDP socket bound to ``bind`` (port 0: a free one); the receive buffer
    enlarged when asked (a smaller one the OS grants still works)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if rcvbuf_bytes:
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
    try:
        s.bind(bind)
    except OSError:
        s.close()
        raise
    s.setblocking(False)
    return s

class MavlinkLink:
    """A bound UDP socket speaking MAVLink 2 (see the module docstring)."""

    def __init__(self, config: LinkConfig) -> None:
        self.config = config
        self.log = RateLimitedLog(logging.getLogger(f"dfav_fc.link.{config.name}"))
        self._sock: socket.socket | None = None
        self._mav = mavlink2.MAVLink(None, srcSystem=config.sysid, srcComponent=config.compid)
        self._parser = mavlink2.MAVLink(None, srcSystem=config.sysid, srcComponent=config.compid)
        self._parser.robust_parsing = True
        self.signature: SignatureChecker | None = None
        if config.signing_key is not None:
            self.signature = SignatureChecker(config.signing_key)
            self._mav.signing.secret_key = config.signing_key
            self._mav.signing.link_id = config.signing_link_id
            self._mav.signing.sign_outgoing = True
            self._mav.signing.timestamp = signing_timestamp_now()
        self.counters: Counter[str] = Counter()
        self._next_signing_save = 0.0
        if self.signature is not None and config.signing_state_file:
            self._load_signing_state(Path(config.signing_state_file))
        self.rx_by_type: Counter[str] = Counter()
        self.tx_by_type: Counter[str] = Counter()

    # ------------------------------------------------------------------ signing state
    def _load_signing_state(self, path: Path) -> None:
        """Restore the timestamps; a missing file is a first start, a bad one is logged and
        moved aside (never fatal: then only the clock and the one-minute rule protect)."""
        if not path.exists():
            return
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(raw, dict) or raw.get("format") != SIGNING_STATE_FORMAT:
                raise ValueError("not a signing state file")
            clean = raw.get("clean") is True
            advance = 0 if clean else int(SIGNING_SAVE_INTERVAL_S * 100_000)
            assert self.signature is not None
            self.signature.restore(raw, advance)
            tx = int(raw.get("tx", 0)) + advance
        except Exception as exc:   # noqa: BLE001 - any bad content: aside, loudly
            self.counters["signing_state_errors"] += 1
            with contextlib.suppress(OSError):
                os.replace(path, path.with_name(path.name + ".corrupt"))
            logging.getLogger("dfav_fc.link").error(
                "%s link: signing state %s unusable (%s: %s); moved aside", self.config.name,
                path, type(exc).__name__, exc)
            return
        self._mav.signing.timestamp = max(self._mav.signing.timestamp, tx + 1,
                                          self.signature.floor + 1)
        self.counters["signing_state_loaded"] += 1

    def save_signing_state(self, now_s: float, clean: bool = False) -> bool:
        """Write the state file if due (every SIGNING_SAVE_INTERVAL_S) or ``clean`` (at
        shutdown: no advance on the next load). False if there is none or it failed."""
        path = self.config.signing_state_file
        if self.signature is None or not path or (not clean and now_s < self._next_signing_save):
            return False
        from dfav_fc.core.registry import atomic_write_text
        state = {"format": SIGNING_STATE_FORMAT, "clean": clean,
                 "tx": int(self._mav.signing.timestamp), **self.signature.state()}
        try:
            atomic_write_text(Path(path), json.dumps(state))
        except OSError as exc:
            self.counters["signing_state_errors"] += 1
            self.log("signing_state", f"{self.config.name} link: cannot save the signing "
                                      f"state {path}: {exc}", logging.ERROR)
            return False
        self._next_signing_save = now_s + SIGNING_SAVE_INTERVAL_S
        self.counters["signing_state_saves"] += 1
        return True

    # ------------------------------------------------------------------ socket
    def open(self) -> tuple[str, int]:
        if self._sock is None:
            self._sock = open_udp(self.config.bind, self.config.rcvbuf_bytes)
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        if self._sock is None:
            raise RuntimeError(f"{self.config.name} link not open")
        host, port = self._sock.getsockname()[:2]
        return host, port

    def fileno(self) -> int:
        if self._sock is None:
            raise RuntimeError(f"{self.config.name} link not open")
        return self._sock.fileno()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def mav(self) -> mavlink2.MAVLink:
        """The encoder (its ``*_encode`` methods build messages for :meth:`send`)."""
        return self._mav

    # ------------------------------------------------------------------ receive
    def poll(self, max_datagrams: int) -> list[tuple[mavlink2.MAVLink_message, tuple[str, int]]]:
        """Drain up to ``max_datagrams`` waiting datagrams (non-blocking)."""
        out: list[tuple[mavlink2.MAVLink_message, tuple[str, int]]] = []
        sock = self._sock
        if sock is None:
            return out
        for _ in range(max_datagrams):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:   # e.g. ECONNREFUSED reported for an earlier send
                self.counters["socket_errors"] += 1
                self.log("socket", f"{self.config.name}: receive error: {exc}", logging.DEBUG)
                continue
            peer = (addr[0], addr[1])
            out.extend((m, peer) for m in self.handle_datagram(data, peer))
        return out

    def handle_datagram(self, data: bytes, addr: tuple[str, int]
                        ) -> list[mavlink2.MAVLink_message]:
        """Parse one datagram into accepted messages; everything else is counted."""
        self.counters["rx_datagrams"] += 1
        p = self._parser
        msgs = self._one_frame(data)
        if msgs is None:
            p.buf, p.buf_index = bytearray(), 0
            p.expected_length = mavlink2.HEADER_LEN_V1 + 2
            p.have_prefix_error = False
            msgs = []
            try:
                msgs = p.parse_buffer(data) or []
            except Exception as exc:  # robust parsing should not raise; never crash on input
                self._reject(f"exception_{type(exc).__name__}", addr)
            if p.buf_len() > 0:
                self._reject("truncated", addr)
            p.buf, p.buf_index = bytearray(), 0
        out = []
        for m in msgs:
            name = m.get_type()
            if name == "BAD_DATA":
                self._reject(_bad_data_category(str(getattr(m, "reason", ""))), addr)
                continue
            if name.startswith("UNKNOWN_"):
                self._reject("unknown_id", addr)
                continue
            if self.signature is not None:
                why = self.signature.check(m.get_msgbuf(), m.get_srcSystem(),
                                           m.get_srcComponent())
                if why:
                    self._reject(why, addr, name)
                    continue
            self.counters["rx_messages"] += 1
            self.rx_by_type[name] += 1
            out.append(m)
        return out

    def _one_frame(self, data: bytes) -> list[mavlink2.MAVLink_message] | None:
        """The datagram of every vehicle sample, one unsigned MAVLink 2 frame and nothing
        else, decoded by pymavlink's own ``decode`` without the byte-wise framing of
        ``parse_buffer`` (a third of its ~35 us). None for anything else, or any error:
        then the robust parser takes the datagram and counts what is wrong with it."""
        if len(data) < 12 or data[0] != 0xFD or data[2] != 0 or len(data) != data[1] + 12:
            return None
        try:
            return [self._parser.decode(bytearray(data))]
        except Exception:  # noqa: BLE001 - the robust path sees the same bytes
            return None

    def _reject(self, reason: str, addr: tuple[str, int], name: str = "") -> None:
        self.counters[f"rejected_{reason}"] += 1
        what = f" {name}" if name else ""
        self.log(reason, f"{self.config.name} link: rejected{what} from {addr[0]}:{addr[1]}: "
                         f"{reason.replace('_', ' ')}")

    # ------------------------------------------------------------------ send
    def pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        mav = self._mav
        if mav.signing.sign_outgoing:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return buf

    def send(self, msg: mavlink2.MAVLink_message, addrs: Iterable[tuple[str, int]]) -> int:
        """Send one message to each address; returns how many sends succeeded."""
        buf = self.pack(msg)
        name = msg.get_type()
        n = 0
        for addr in addrs:
            if self._sock is None:
                break
            try:
                self._sock.sendto(buf, addr)
            except OSError as exc:   # refused, unreachable, full buffer: count, never raise
                self.counters["tx_errors"] += 1
                self.log(f"tx_{addr}", f"{self.config.name} link: send {name} to "
                                       f"{addr[0]}:{addr[1]} failed: {exc}", logging.INFO)
                continue
            n += 1
            self.tx_by_type[name] += 1
        self.counters["tx_messages"] += n
        return n

    def stats(self) -> dict:
        c = dict(self.counters)
        rejected = {k[len("rejected_"):]: v for k, v in c.items() if k.startswith("rejected_")}
        return {"bind": f"{self.address[0]}:{self.address[1]}" if self._sock else None,
                "rx_datagrams": c.get("rx_datagrams", 0), "rx_messages": c.get("rx_messages", 0),
                "tx_messages": c.get("tx_messages", 0), "tx_errors": c.get("tx_errors", 0),
                "socket_errors": c.get("socket_errors", 0), "rejected": rejected,
                "rejected_total": sum(rejected.values()), "signing": self.signature is not None,
                "rx_by_type": dict(self.rx_by_type), "tx_by_type": dict(self.tx_by_type)}


def parse_address(text: str) -> tuple[str, int]:
    """``"host:port"`` -> ``(host, port)``: the address syntax of every UDP option.

    ``host`` is an IPv4 literal or a name; names are resolved where the address is used
    (:class:`ResolvedAddress`), not here, so a name that does not resolve yet (a container
    not started) is not a configuration error."""
    host, sep, port = str(text).strip().rpartition(":")
    if not sep or not host:
        raise ValueError(f"address must be host:port, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"address port must be an integer, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"address port must be 0..65535, got {text!r}")
    return host, p


def parse_addresses(text: str) -> tuple[tuple[str, int], ...]:
    """Comma-separated ``host:port`` list (empty text: no addresses)."""
    return tuple(parse_address(t) for t in str(text).split(",") if t.strip())


def resolve_address(addr: tuple[str, int]) -> tuple[str, int]:
    """The IPv4 (host, port) of a name or literal, as recvfrom reports a source; OSError if
    the name does not resolve."""
    infos = socket.getaddrinfo(addr[0], addr[1], socket.AF_INET, socket.SOCK_DGRAM)
    if not infos:
        raise OSError(f"{addr[0]} has no IPv4 address")
    host, port = infos[0][4][:2]
    return str(host), int(port)


class ResolvedAddress:
    """A configured ``host:port``, resolved once at start and again after a failure.

    Datagrams report their source as an IP, so a source check must compare against the
    resolved address, not the name (``('172.18.0.3', 14560) != ('sim', 14560)``). A failure is
    a name that did not resolve (retried every ``retry_s``), a send error, or a datagram from
    another source (the peer may have moved: a container restarted with a new IP); each
    re-resolves at most every ``retry_s`` (wall time passed in, so this stays testable).
    """

    def __init__(self, addr: tuple[str, int], retry_s: float = 1.0,
                 now_s: float | None = None) -> None:
        self.configured = (str(addr[0]), int(addr[1]))
        self.retry_s = retry_s
        self.resolved: tuple[str, int] | None = None
        self.error = ""
        self.resolutions = 0
        self._last_try: float | None = None
        self.refresh(time.monotonic() if now_s is None else now_s, force=True)

    def refresh(self, now_s: float, force: bool = False) -> tuple[str, int] | None:
        """Resolve again (unless tried less than ``retry_s`` ago); the resolved address."""
        if not force and self._last_try is not None and now_s - self._last_try < self.retry_s:
            return self.resolved
        self._last_try = now_s
        try:
            new = resolve_address(self.configured)
        except (OSError, UnicodeError) as exc:
            self.error = f"cannot resolve {self.configured[0]}: {exc}"
            return self.resolved      # keep the last good one, if any
        self.error = ""
        self.resolutions += 1
        self.resolved = new
        return new

    def get(self, now_s: float) -> tuple[str, int] | None:
        """The resolved address; while there is none, a (rate-limited) new try."""
        return self.resolved if self.resolved is not None else self.refresh(now_s)

    def matches(self, source: tuple[str, int], now_s: float) -> bool:
        """Whether a datagram's source is this address (re-resolving once on a mismatch)."""
        if self.resolved is not None and source == self.resolved:
            return True
        return self.refresh(now_s) == source
