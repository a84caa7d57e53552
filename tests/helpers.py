"""Small helpers several test modules share (import as ``from helpers import ...``)."""

import time
from pathlib import Path

from ground_tools.launcher import free_tcp_port


def free_port() -> int:
    """A TCP port on loopback that is free now (Zenoh endpoints, HTTP servers)."""
    return free_tcp_port()


def wait_until(pred, timeout_s: float = 10.0) -> bool:
    """Poll ``pred`` every 10 ms until it holds or ``timeout_s`` passes; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


class MavproxySession:
    """MAVProxy headless (no console, no map), driven through its stdin; every output
    line is kept (``lines``) and can be waited for."""

    def __init__(self, master: str, workdir, modules: str = "param,arm,wp,link",
                 extra: tuple[str, ...] = ()) -> None:
        import queue
        import subprocess
        import sys
        import threading

        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._pos = 0
        self.proc = subprocess.Popen(
            [sys.executable, mavproxy_exe(), f"--master={master}",
             f"--state-basedir={workdir}", f"--default-modules={modules}", *extra],
            cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, bufsize=1)
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip())

    def _drain(self, timeout_s: float) -> None:
        import queue
        try:
            self.lines.append(self._q.get(timeout=timeout_s))
            while True:
                self.lines.append(self._q.get_nowait())
        except queue.Empty:
            pass

    def say(self, cmd: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def wait(self, fragment: str, timeout_s: float, regex: bool = False) -> str | None:
        """The first line after the previous match that contains ``fragment`` (or matches it
        as a regular expression), or None."""
        import re
        t_end = time.monotonic() + timeout_s
        while True:
            for i in range(self._pos, len(self.lines)):
                if (re.search(fragment, self.lines[i]) if regex else fragment in self.lines[i]):
                    self._pos = i + 1
                    return self.lines[i]
            if time.monotonic() >= t_end:
                return None
            self._drain(0.1)

    def wait_for_vehicle_state(self, timeout_s: float) -> bool:
        """True once MAVProxy has a LOCAL_POSITION_NED from the daemon, which sends it only
        with the vehicle's state: what ``ground_tools.client.arm_and_take_off`` waits for
        before arming (a simulator still starting on a busy machine means no state yet,
        and arming is refused)."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.say("status LOCAL_POSITION_NED")
            if self.wait("LOCAL_POSITION_NED {", min(2.0, max(0.1, t_end - time.monotonic()))):
                return True
        return False

    def tail(self, n: int = 40) -> str:
        """The last lines, without the echo of repeated commands (MAVProxy's `position`)."""
        return "\n".join([ln for ln in self.lines if not ln.startswith("x:")][-n:])

    def collect(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self._drain(0.1)

    def close(self) -> None:
        import subprocess
        if self.proc.poll() is None:       # MAVProxy's "exit" can hang on its threads
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


_FIFO: list[str] = []


def fifo_refusal() -> str:
    """"" when this machine lets a process take SCHED_FIFO (root with CAP_SYS_NICE, or an
    RLIMIT_RTPRIO that allows it), else why not: asked once, of a fresh interpreter, so
    the test process itself never becomes a real-time one. (Root in a container often
    lacks CAP_SYS_NICE, so the user id says nothing.)"""
    if not _FIFO:
        import subprocess
        import sys
        res = subprocess.run(
            [sys.executable, "-c", "from dfav_fc.adapters.sched import request_fifo; "
             "print(request_fifo(1).reason)"], capture_output=True, text=True, timeout=60)
        _FIFO.append(res.stdout.strip() if res.returncode == 0 else res.stderr[-300:])
    return _FIFO[0]


def in_ci() -> bool:
    """True when the environment says CI (``CI`` set, as GitHub Actions and most CI do)."""
    import os
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def dev_client_missing(what: str):
    """A client of the ``dev`` extra is missing: skip on a developer's machine, but fail
    in CI, which installs ``.[dev]``: there a missing client is a broken set-up, and a skip
    would hide that the test never ran."""
    import pytest
    msg = f"{what} not installed (it is in the dev extra: pip install -e '.[dev]')"
    if in_ci():
        pytest.fail(f"{msg}; CI is set, so this fails instead of skipping", pytrace=False)
    pytest.skip(msg)


def require_mavproxy() -> str:
    """mavproxy.py, or :func:`dev_client_missing`."""
    exe = mavproxy_exe()
    if exe is None:
        dev_client_missing("MAVProxy (mavproxy.py)")
    return exe


def require_module(name: str, minversion: str | None = None):
    """``import name`` (at least ``minversion``), or :func:`dev_client_missing`."""
    import pytest
    try:
        return pytest.importorskip(name, minversion=minversion)
    except pytest.skip.Exception:
        dev_client_missing(f"{name}>={minversion}" if minversion else name)


def mavproxy_exe() -> str | None:
    """mavproxy.py of this venv, else the one on PATH, else None."""
    import shutil
    import sys
    from pathlib import Path
    local = Path(sys.executable).with_name("mavproxy.py")
    return str(local) if local.exists() else shutil.which("mavproxy.py")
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
