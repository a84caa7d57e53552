"""Small helpers several test modules share (import as ``from helpers import ...``)."""

import socket
import time
from pathlib import Path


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


def seed_registry(path: Path, versions: int) -> None:
    """Versions 1..n of a (zero) model with the learner's library, as if learned before."""
    import numpy as np

    from dfav_fc.core.library import N_OUT, default_library
    from dfav_fc.core.params import VehicleParams
    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.core.sindy import SparseModel

    names = tuple(default_library(VehicleParams()).names)
    reg = ModelRegistry(path)
    for v in range(versions):
        m = SparseModel(np.zeros((len(names), N_OUT)), names, (0.05,) * N_OUT,
                        np.ones(len(names)), np.ones(N_OUT), np.full(N_OUT, 0.1), 100)
        reg.store(m, v or None, {"seeded": True}, 1000 * v)
