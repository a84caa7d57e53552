"""Real-time scheduling of the daemon's control thread (Linux ``SCHED_FIFO``).

Why: on a loaded machine the control step is preempted by whatever else is runnable (the
learner's worker process, the simulator, a ground station). Measured on this 2-core machine
(``dfav-fc bench link``, learned-dob with its learner): in the slowest 1 % of steps the
controller's wall time was 6.1 ms for 2.6 ms of CPU time; under ``SCHED_FIFO`` no ordinary
process preempts the thread. A flight stack's control loop runs at a real-time priority
(PX4 on Linux does); the learner, the telemetry and anything else stay ordinary.

Only the calling thread is changed (Linux schedules threads, not processes), with
``SCHED_RESET_ON_FORK``: every thread and process it starts afterwards (the learner's worker
process, a restarted learner thread, the bus's threads) begins on ordinary scheduling
(``tests/test_sched.py`` checks both). Without the privilege (``CAP_SYS_NICE``, or an
``RLIMIT_RTPRIO`` that allows the priority) the request is refused and the thread runs on
as it was: :class:`Scheduling` says why.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

MAX_PRIORITY = 99           # SCHED_FIFO's range on Linux is 1..99
# What docker/compose.yaml runs the daemon at, and what the demo and ``bench link`` ask for
# (the daemon's own default is 0: a real-time thread is the deployment's choice).
DEPLOYMENT_PRIORITY = 20


@dataclass(frozen=True)
class Scheduling:
    """What the control thread runs under: ``policy`` "fifo" or "other"."""

    policy: str
    priority: int = 0
    requested: int = 0          # the priority asked for (0: none)
    reason: str = ""            # why not, when one was asked for and refused

    def describe(self) -> str:
        if self.policy == "fifo":
            return f"SCHED_FIFO priority {self.priority}"
        if self.requested:
            return f"ordinary scheduling (SCHED_FIFO {self.requested} refused: {self.reason})"
        return "ordinary scheduling"

    def as_dict(self) -> dict:
        return {"policy": self.policy, "priority": self.priority,
                "requested": self.requested, "reason": self.reason}


def request_fifo(priority: int) -> Scheduling:
    """Run the calling thread under ``SCHED_FIFO`` at ``priority`` (1..99; 0: leave it)."""
    if not 0 <= int(priority) <= MAX_PRIORITY:
        raise ValueError(f"real-time priority must be in 0..{MAX_PRIORITY}, got {priority}")
    if priority == 0:
        return Scheduling("other")
    if not hasattr(os, "SCHED_RESET_ON_FORK"):
        return Scheduling("other", requested=priority, reason="not supported on this system")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(int(priority)))
    except OSError as exc:
        return Scheduling("other", requested=priority,
                          reason=f"{exc.strerror or exc} (needs CAP_SYS_NICE)")
    return Scheduling("fifo", priority, requested=priority)

