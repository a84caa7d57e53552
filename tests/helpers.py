"""Small helpers several test modules share (import as ``from helpers import ...``)."""

import socket
import time


def free_port() -> int:
    """A TCP port on loopback that is free now (Zenoh endpoints, HTTP servers)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout_s: float = 10.0) -> bool:
    """Poll ``pred`` every 10 ms until it holds or ``timeout_s`` passes; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())
