"""A UDP relay that lies: it drops, delays, duplicates and reorders datagrams at set rates.

For tests of links that are not perfect (docs/reliability.md): put it between a client and a server
on loopback. The client sends to :attr:`LossyRelay.listen_addr`; the relay forwards each
datagram to ``target`` from its own upstream socket (:attr:`LossyRelay.upstream_addr`, the
address the server sees, and must trust); the server's answers go back to the newest
client address. Each direction has its own :class:`LinkFaults` and counters; a seeded
random generator makes a run repeatable (the arrival times still depend on the machine).

``python -m ground_tools.lossy_relay --listen 127.0.0.1:14590 --target 127.0.0.1:14580
--drop 0.05 --jitter 0.02`` runs one by hand.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import math
import random
import select
import signal
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass


@dataclass(frozen=True)
class LinkFaults:
    """What one direction does to each datagram (rates are probabilities per datagram)."""

    drop: float = 0.0           # lost
    duplicate: float = 0.0      # delivered twice (the copy ``duplicate_gap_s`` later)
    reorder: float = 0.0        # held back ``reorder_s`` more, so later ones overtake it
    delay_s: float = 0.0        # fixed delay
    jitter_s: float = 0.0       # plus a uniform random delay in [0, jitter_s]
    reorder_s: float = 0.03
    duplicate_gap_s: float = 0.001

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_s", "duplicate_gap_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise ValueError(f"{name} must be in [0, 10] s, got {v!r}")


class LossyRelay:
    """The relay (see the module docstring); ``start()`` runs it in a thread."""

    def __init__(self, target: tuple[str, int], up: LinkFaults = LinkFaults(),
                 down: LinkFaults = LinkFaults(), listen: tuple[str, int] = ("127.0.0.1", 0),
                 seed: int = 0) -> None:
        self.target = target
        self.faults = {"up": up, "down": down}
        self._rng = random.Random(seed)
        self.client_side = self._socket(listen)
        self.server_side = self._socket(("127.0.0.1", 0))
        self.client_addr: tuple[str, int] | None = None
        self.counters: dict[str, Counter[str]] = {"up": Counter(), "down": Counter()}
        self._queue: list[tuple[float, int, str, bytes]] = []   # (due, seq, direction, data)
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lossy-relay", daemon=True)

    @staticmethod
    def _socket(bind: tuple[str, int]) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind(bind)
        s.setblocking(False)
        return s

    @property
    def listen_addr(self) -> tuple[str, int]:
        """Give this to the client as the server's address."""
        return self.client_side.getsockname()[:2]

    @property
    def upstream_addr(self) -> tuple[str, int]:
        """The source address the server sees."""
        return self.server_side.getsockname()[:2]

    def start(self) -> LossyRelay:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.client_side.close()
        self.server_side.close()

    def stats(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {d: dict(c) for d, c in self.counters.items()}

    # ------------------------------------------------------------------ internals
    def _schedule(self, direction: str, data: bytes, now: float) -> None:
        f, c, rng = self.faults[direction], self.counters[direction], self._rng
        c["received"] += 1
        if rng.random() < f.drop:
            c["dropped"] += 1
            return
        due = now + f.delay_s + (rng.uniform(0.0, f.jitter_s) if f.jitter_s else 0.0)
        if rng.random() < f.reorder:
            c["reordered"] += 1
            due += f.reorder_s
        copies = [due]
        if rng.random() < f.duplicate:
            c["duplicated"] += 1
            copies.append(due + f.duplicate_gap_s)
        for t in copies:
            self._seq += 1
            heapq.heappush(self._queue, (t, self._seq, direction, data))

    def _deliver(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._queue)
            if direction == "up":
                sock, dest = self.server_side, self.target
            else:
                sock, dest = self.client_side, self.client_addr
            if dest is None:
                continue
            try:
                sock.sendto(data, dest)
                self.counters[direction]["delivered"] += 1
            except OSError:
                self.counters[direction]["send_errors"] += 1

    def _run(self) -> None:
        socks = [self.client_side, self.server_side]
        while not self._stop.is_set():
            now = time.monotonic()
            wait = 0.05 if not self._queue else max(0.0, min(0.05, self._queue[0][0] - now))
            try:
                ready, _, _ = select.select(socks, [], [], wait)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            with self._lock:
                for s in ready:
                    for _ in range(256):
                        try:
                            data, addr = s.recvfrom(65535)
                        except OSError:   # empty, or an ICMP error for an earlier send
                            break
                        if s is self.client_side:
                            self.client_addr = (addr[0], addr[1])
                            self._schedule("up", data, now)
                        else:
                            self._schedule("down", data, now)
                self._deliver(time.monotonic())


# ---------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    from dfav_fc.adapters.mavlink_link import parse_address, resolve_address

    p = argparse.ArgumentParser(prog="python -m ground_tools.lossy_relay",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", default="127.0.0.1:0", help="clients send here")
    p.add_argument("--target", required=True, help="the server, host:port")
    for name in ("drop", "duplicate", "reorder"):
        p.add_argument(f"--{name}", type=float, default=0.0, help=f"{name} rate, both ways")
    p.add_argument("--delay", type=float, default=0.0, help="fixed delay, s")
    p.add_argument("--jitter", type=float, default=0.0, help="random extra delay up to, s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="stop after, s")
    a = p.parse_args(argv)
    try:
        faults = LinkFaults(a.drop, a.duplicate, a.reorder, a.delay, a.jitter)
        relay = LossyRelay(resolve_address(parse_address(a.target)), faults, faults,
                           resolve_address(parse_address(a.listen)), a.seed)
    except (ValueError, OSError) as exc:
        print(f"lossy_relay: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    relay.start()
    print(f"lossy_relay: {relay.listen_addr[0]}:{relay.listen_addr[1]} -> "
          f"{a.target} (from {relay.upstream_addr[0]}:{relay.upstream_addr[1]})", flush=True)
    stop.wait(a.duration)
    relay.stop()
    print(json.dumps(relay.stats()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
