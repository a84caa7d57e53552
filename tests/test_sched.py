"""The control thread's real-time scheduling (dfav_fc/adapters/sched.py), for real.

Every case runs in a fresh interpreter: the test process itself must never become a
real-time one. As root (CAP_SYS_NICE) a request is granted; an unprivileged user gets it
only up to its RLIMIT_RTPRIO (what docker/compose.yaml grants the daemon's container), and
is refused above it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import fifo_refusal

from dfav_fc.adapters import sched

PROBE = r"""
import json, os, resource, sys, threading
from dfav_fc.adapters import sched
rtprio, user, prio = (int(a) for a in sys.argv[1:4])
if rtprio >= 0:
    try:
        resource.setrlimit(resource.RLIMIT_RTPRIO, (rtprio, rtprio))
    except ValueError as exc:                   # no CAP_SYS_RESOURCE to raise it
        print(json.dumps({"skip": f"cannot set RLIMIT_RTPRIO {rtprio}: {exc}"}))
        sys.exit(0)
if user:
    os.setgid(65534); os.setuid(65534)          # nobody: no CAP_SYS_NICE
got = sched.request_fifo(prio)
pol = lambda: os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
out = {"got": got.as_dict(), "describe": got.describe(), "main": pol(),
       "fifo": os.SCHED_FIFO, "other": os.SCHED_OTHER}
def later():
    out["thread"] = pol()
t = threading.Thread(target=later); t.start(); t.join()
r, w = os.pipe()
if os.fork() == 0:                              # a child process (the learner's worker)
    os.write(w, str(os.sched_getscheduler(0)).encode()); os._exit(0)
os.close(w); out["child"] = int(os.read(r, 16)); os.wait()
out["main_after"] = pol()
print(json.dumps(out))
"""


def _probe(priority: int, rtprio: int = -1, unprivileged: bool = False) -> dict:
    res = subprocess.run([sys.executable, "-c", PROBE, str(rtprio), str(int(unprivileged)),
                          str(priority)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="needs root (setuid, setrlimit)")


def _require_fifo() -> None:
    why = fifo_refusal()
    if why:
        pytest.skip(f"this machine grants no SCHED_FIFO: {why}")


def test_a_granted_request_changes_only_the_calling_thread_never_what_it_starts():
    _require_fifo()
    out = _probe(20)
    assert out["got"] == {"policy": "fifo", "priority": 20, "requested": 20, "reason": ""}
    assert out["describe"] == "SCHED_FIFO priority 20"
    assert out["main"] == out["fifo"] and out["main_after"] == out["fifo"]
    # SCHED_RESET_ON_FORK: a thread or a process started afterwards begins ordinary
    assert out["thread"] == out["other"]
    assert out["child"] == out["other"]


@needs_root
def test_an_unprivileged_user_is_refused_and_runs_on_as_it_was():
    soft, _ = __import__("resource").getrlimit(__import__("resource").RLIMIT_RTPRIO)
    refused = _probe(soft + 10, unprivileged=True)
    assert refused["got"]["policy"] == "other"
    assert refused["got"]["requested"] == soft + 10
    assert "CAP_SYS_NICE" in refused["got"]["reason"]
    assert "refused" in refused["describe"]
    assert refused["main"] == refused["other"]


@needs_root
def test_rlimit_rtprio_grants_an_unprivileged_user_up_to_its_value():
    """What docker/compose.yaml's ``ulimits: rtprio`` gives the non-root daemon."""
    ok = _probe(20, rtprio=20, unprivileged=True)
    if "skip" in ok:
        pytest.skip(ok["skip"])
    assert ok["got"]["policy"] == "fifo" and ok["main"] == ok["fifo"]
    above = _probe(30, rtprio=20, unprivileged=True)
    assert above["got"]["policy"] == "other" and above["main"] == above["other"]


def test_no_request_leaves_the_thread_alone_and_out_of_range_is_an_error():
    out = _probe(0)
    assert out["got"] == {"policy": "other", "priority": 0, "requested": 0, "reason": ""}
    assert out["describe"] == "ordinary scheduling"
    assert out["main"] == out["other"]
    for bad in (-1, 100):
        with pytest.raises(ValueError, match="0..99"):
            sched.request_fifo(bad)


def _policy(tid: int) -> int:
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK


def test_the_daemon_runs_only_its_control_thread_real_time():
    """``dfav-fc run --rt-priority 10`` with its learner's worker process: the loop's thread
    under SCHED_FIFO, the learner's receiver thread and its worker process ordinary."""
    _require_fifo()
    from ground_tools.launcher import Stack

    stack = Stack(daemon_args=("--rt-priority", "10", "--log-level", "warning")).start()
    try:
        assert "control thread: SCHED_FIFO priority 10" in stack.ready_line
        pid = stack.daemon.pid
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        assert _policy(pid) == os.SCHED_FIFO
        assert os.sched_getparam(pid).sched_priority == 10
        others = [t for t in tids if t != pid]
        assert others and all(_policy(t) == os.SCHED_OTHER for t in others)
        children = [int(c) for t in tids
                    for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()]
        assert children, "the learner's worker process is a child of the daemon"
        assert all(_policy(c) == os.SCHED_OTHER for c in children)
    finally:
        daemon = stack.stop()[0]
    assert daemon["scheduling"] == {"policy": "fifo", "priority": 10, "requested": 10,
                                    "reason": ""}


REFUSED = r"""
import json, logging, os
logging.basicConfig(level=logging.WARNING)
from dfav_fc.daemon import Daemon, DaemonConfig
d = Daemon(DaemonConfig(rt_priority=10))
os.setgid(65534); os.setuid(65534)          # nobody: no CAP_SYS_NICE
got = d.enter_realtime()
print(json.dumps({"stats": d.stats()["scheduling"], "same": d.enter_realtime() is got,
                  "policy": os.sched_getscheduler(0), "other": os.SCHED_OTHER,
                  "texts": d.ground.counters["statustext_sent"]}))
"""


@needs_root
def test_a_daemon_refused_real_time_says_so_and_runs_on():
    res = subprocess.run([sys.executable, "-c", REFUSED], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["stats"]["policy"] == "other" and out["stats"]["requested"] == 10
    assert "CAP_SYS_NICE" in out["stats"]["reason"]
    assert out["policy"] == out["other"] and out["same"]      # asked once, runs on as it was
    assert out["texts"] == 1                                 # the ground is told, once
    assert "control thread: ordinary scheduling (SCHED_FIFO 10 refused" in res.stderr


def test_the_demo_reads_the_control_thread_from_the_daemons_start_up_line():
    from ground_tools.demo import _control_thread_of

    log = ("dfav-fc WARNING: something\n"
           "dfav-fc run: ready in 1.2 s; vehicle link ...; learner builtin; control thread: "
           "SCHED_FIFO priority 20\n")
    assert _control_thread_of(log) == "SCHED_FIFO priority 20"
    assert _control_thread_of("dfav-fc run: start-up failed: OSError\n") is None
