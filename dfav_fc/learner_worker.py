"""The daemon's built-in learner in a worker process of its own.

Why: in a thread, the learner shares the interpreter lock with the control loop. Its
per-sample work and its fits then delay control steps, and a delayed command is a
latency the loop must absorb (``dfav_fc.loop``). Measured on this 2-core machine with the
test suite beside it, realtime flights of learned-dob (take-off, a position setpoint,
land): with the thread, the control step's p99 was 65-130 ms and 3 of 3 flights were lost.
With ``--learner off`` it was 28 ms and the vehicle landed on its spot
(docs/reliability.md). In a process of its own the learner takes no time from the loop.

:class:`LearnerWorker` has the interface of :class:`dfav_fc.learner.LearnerThread` that
the stack, the hand-off and the bus use. The worker runs the same ``LearnerThread.process``
on the same samples, in the same order. Every model it publishes comes back before the
progress mark of the sample that produced it, so the lockstep hand-off (which waits for
progress) gives the same flight as with the thread.

Wire format, parent -> worker: one message per batch of up to ``BATCH_MAX`` samples,
each ``<q22d`` (t_us; x, u, specific force, gyro), or ``b"stop"``. Worker -> parent:
pickled tuples ``("ready", record, status, names)``, ``("record", record,
measurement_t_us)``, ``("progress", n_done, t_us, version)`` (once it has caught up),
``("status", status)``. The worker is spawned, never forked: the daemon has Zenoh's
threads.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import select
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dfav_fc.core.discrepancy import Measurement
from dfav_fc.learner import SampleWatermark

SAMPLE = struct.Struct("<q22d")
# Samples per message at most: one write of <= PIPE_BUF (4096) bytes is atomic.
BATCH_MAX = 20
# Samples per message when not forced (0.1 s at the IMU's 100 Hz, the hand-off's budget):
# every write wakes the worker, which cost the writer ~0.2-2 ms on this 2-core machine.
BATCH = 10
STATUS_EVERY = 20          # samples between status reports (and one after every model)
READY_TIMEOUT_S = 120.0    # a spawned interpreter imports numpy, CasADi, the library


def encode_sample(m: Measurement) -> bytes:
    vals = np.concatenate([np.asarray(m.x, float).ravel(), np.asarray(m.u, float).ravel(),
                           np.asarray(m.specific_force_frd_m_s2, float).ravel(),
                           np.asarray(m.gyro_frd_rad_s, float).ravel()])
    if vals.size != 22:
        raise ValueError(f"a measurement has 22 values, got {vals.size}")
    return SAMPLE.pack(int(m.t_us), *vals)


def decode_sample(buf: bytes) -> Measurement:
    t_us, *v = SAMPLE.unpack(buf)
    a = np.asarray(v, dtype=float)
    return Measurement(int(t_us), a[0:12], a[12:16], a[16:19], a[19:22])


def decode_samples(buf: bytes) -> list[Measurement]:
    """A message of one or more samples (a batch, ``LearnerWorker.flush``)."""
    if not buf or len(buf) % SAMPLE.size:
        raise ValueError(f"a sample message of {len(buf)} bytes")
    return [decode_sample(buf[i:i + SAMPLE.size]) for i in range(0, len(buf), SAMPLE.size)]


def _worker_main(conn_in, conn_out, params, config, registry_dir: str | None) -> None:
    """The worker process: a LearnerThread driven synchronously, sample by sample."""
    import signal
    from pathlib import Path

    # Ctrl-C reaches the whole process group: the daemon stops its worker itself (b"stop",
    # or the pipe closing when it exits), so the worker neither dies first nor prints.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    from dfav_fc.core.registry import ModelRegistry
    from dfav_fc.learner import LearnerThread

    def on_update(record) -> None:
        conn_out.send(("record", record, learner.measurement_t_us))
        conn_out.send(("status", learner.status()))

    try:
        registry = ModelRegistry(Path(registry_dir)) if registry_dir else None
        learner = LearnerThread(params, config, registry=registry, on_update=[on_update])
    except Exception as exc:  # noqa: BLE001 - the daemon reports it as its own start-up error
        try:
            conn_out.send(("error", exc))
        except Exception:  # noqa: BLE001 - an exception that does not pickle
            conn_out.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
        return
    conn_out.send(("ready", learner.current, learner.status(), tuple(learner.library.names)))
    n_done = 0
    running = True
    while True:
        try:
            buf = conn_in.recv_bytes()
        except (EOFError, OSError):
            break                                   # the daemon is gone
        if buf == b"stop":
            break
        try:
            samples = decode_samples(buf)
        except (struct.error, ValueError):
            samples = [None]                        # a malformed message: counted
        for m in samples:
            if running:
                if m is None:
                    learner._counters["errors"] += 1
                else:
                    running = learner.process_guarded(m)
            n_done += 1
        if not conn_in.poll():
            # Caught up: one progress mark for everything processed so far (a mark per
            # sample woke the daemon's receiver, and took its interpreter lock, 100 times
            # a second). The lockstep hand-off waits for exactly this: all queued samples.
            cur = learner.current
            conn_out.send(("progress", n_done, learner.measurement_t_us,
                           0 if cur is None else int(cur.version)))
        if n_done % STATUS_EVERY == 0 or not running:
            conn_out.send(("status", learner.status()))
    with contextlib.suppress(OSError):
        conn_out.send(("status", learner.status()))


class LearnerWorker(SampleWatermark):
    """``LearnerThread``'s control-side interface, backed by a worker process."""

    def __init__(self, params, config=None, registry_dir: str | None = None,
                 library_names: tuple[str, ...] | None = None,
                 ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        from dfav_fc.learner import LearnerConfig

        self.config = config or LearnerConfig()
        self.params = params
        ctx = mp.get_context("spawn")
        child_in, self._to_worker = ctx.Pipe(duplex=False)
        self._from_worker, child_out = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_worker_main, name="dfav-learner",
                                 args=(child_in, child_out, params, self.config, registry_dir),
                                 daemon=True)
        self._proc.start()
        child_in.close()
        child_out.close()
        if not self._from_worker.poll(ready_timeout_s):
            self._proc.kill()
            raise RuntimeError(f"learner worker not ready in {ready_timeout_s:g} s")
        try:
            first = self._from_worker.recv()
        except (EOFError, OSError):
            self._proc.join(5.0)
            raise RuntimeError(f"learner worker exited at start ({self._proc.exitcode})"
                               ) from None
        if first[0] == "error":              # as the thread would have raised it
            self._proc.join(5.0)
            raise first[1]
        kind, record, status, names = first
        if kind != "ready":
            raise RuntimeError(f"learner worker: unexpected first message {kind!r}")
        if library_names is not None and tuple(names) != tuple(library_names):
            self._proc.kill()
            raise RuntimeError("learner worker's library differs from the controller's")
        self.current = record
        self.measurement_t_us: int | None = None
        self._status: dict[str, Any] = status
        self._callbacks: list[Callable] = []
        self._lock = threading.Lock()
        self._init_watermark(0 if record is None else int(record.version))
        self._offered = 0
        self._dropped = 0
        # Samples are written by the caller itself, without blocking: a sender thread fed
        # by a queue cost the control thread ~0.6 ms per sample in lock hand-overs (the
        # woken thread takes the interpreter lock). The pipe's buffer is the queue.
        os.set_blocking(self._to_worker.fileno(), False)
        # And in batches: every write woke the worker, and on this 2-core machine a
        # wake-up cost the writer ~0.2 ms. The hand-off flushes at each control step
        # (``flush``), before it waits for the learner.
        self._pending: list[bytes] = []
        self._pending_block_s = 0.0
        self._stopped = False
        self._receiver = threading.Thread(target=self._receive_loop, name="dfav-learner-rx",
                                          daemon=True)

    # ------------------------------------------------------------------ control side
    def add_callback(self, fn: Callable) -> None:
        with self._lock:
            self._callbacks.append(fn)

    def offer(self, sample: Measurement, block_s: float = 0.0) -> bool:
        """As ``LearnerThread.offer``: queued (waiting at most ``block_s``) or dropped."""
        with self._lock:
            self._offered += 1
        if not self.alive:
            with self._lock:
                self._dropped += 1
            return False
        try:
            buf = encode_sample(sample)
        except (ValueError, struct.error):
            with self._lock:
                self._dropped += 1
            return False
        self._pending.append(buf)
        self._pending_block_s = max(self._pending_block_s, block_s)
        self._queued()
        if len(self._pending) >= BATCH_MAX:
            self.flush()
        return True

    def flush(self, force: bool = True) -> None:
        """Write the samples offered since the last flush as one message; ``force=False``:
        only once there are ``BATCH`` (the stack asks after every command, the hand-off
        forces it before it waits). Those the pipe cannot take are dropped, and counted:
        the worker is gone, or (realtime) so far behind that its pipe is full."""
        if not self._pending or (not force and len(self._pending) < BATCH):
            return
        batch, self._pending = self._pending, []
        block_s, self._pending_block_s = self._pending_block_s, 0.0
        if not self._write(b"".join(batch), block_s):
            with self._lock:
                self._dropped += len(batch)
            self._unqueued(len(batch))

    def _write(self, buf: bytes, block_s: float) -> bool:
        """One message into the pipe, or False: full for ``block_s``, or the worker gone.

        A message this small (<= PIPE_BUF with its length header) is written by one
        ``write``, whole or not at all, so a full pipe never leaves half a message."""
        deadline = time.monotonic() + block_s
        while True:
            try:
                self._to_worker.send_bytes(buf)
                return True
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                select.select([], [self._to_worker.fileno()], [], min(remaining, 0.05))
            except (OSError, ValueError):
                return False                 # the worker is gone: alive says so

    def wait_processed(self, n: int, timeout_s: float) -> bool:
        self.flush()              # what it waits for may still be in the batch
        return super().wait_processed(n, timeout_s)

    def start(self) -> LearnerWorker:
        self._receiver.start()
        return self

    def stop(self, timeout_s: float | None = 5.0) -> None:
        if self._stopped:
            return
        self.flush()
        self._stopped = True
        if not self._write(b"stop", 1.0):
            # Full (the worker is far behind) or gone: closing the pipe ends it too.
            with contextlib.suppress(OSError):
                self._to_worker.close()
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        if self._receiver.is_alive():
            self._receiver.join(timeout_s)
        with self._lock:
            self._status["stopped_reason"] = self._status.get("stopped_reason") or "stopped"

    @property
    def alive(self) -> bool:
        return not self._stopped and self._proc.is_alive() and (
            self._receiver.is_alive() or not self._receiver.ident)

    def status(self) -> dict[str, Any]:
        with self._lock:
            st = dict(self._status)
            counters = dict(st.get("counters", {}))
            counters["offered"] = self._offered
            counters["dropped_queue_full"] = self._dropped
            st["counters"] = counters
        st["alive"] = self.alive
        if not st["alive"] and not st.get("stopped_reason") and not self._stopped \
                and self._proc.exitcode is not None:
            # reaped before the receiver thread recorded it: the same reason, now
            st["stopped_reason"] = self._exit_reason()
        st["worker"] = "process"
        st["worker_pid"] = self._proc.pid
        st["queue_depth"] = self._n_queued - self._n_done
        return st

    def _exit_reason(self) -> str:
        return f"worker process exited ({self._proc.exitcode})"

    # ------------------------------------------------------------------ threads
    def _receive_loop(self) -> None:
        while True:
            try:
                msg = self._from_worker.recv()
            except (EOFError, OSError):
                self._proc.join(2.0)         # reaped: its exit code is the report
                if not self._stopped:
                    with self._lock:
                        self._status["stopped_reason"] = self._exit_reason()
                with self._done:
                    self._done.notify_all()  # a waiting hand-off sees alive == False
                return
            kind = msg[0]
            if kind == "record":
                _, record, t_us = msg
                self.measurement_t_us = t_us
                self.current = record
                with self._lock:
                    callbacks = list(self._callbacks)
                for fn in callbacks:
                    try:
                        fn(record)
                    except Exception as exc:  # noqa: BLE001 - as the thread's callbacks
                        with self._lock:
                            self._status["last_error"] = f"callback: {exc!r}"
            elif kind == "progress":
                _, n, t_us, version = msg
                self.measurement_t_us = t_us
                self._processed(n, t_us, version)
            elif kind == "status":
                with self._lock:
                    self._status = msg[1]
