"""The study's runs as Ray tasks: a local Ray runtime or a running cluster.

Why Ray and not our own scheduler: the people who run large studies already run Ray
clusters (RLlib, Tune); ``ray start --head`` on one machine and ``ray start --address`` on
the others is all a second machine needs (docs/deployment.md).

The runs are deterministic (the flight stack's lockstep hand-off), so a run gives the same
result on any worker, and ``table2.csv`` is byte-identical to the local pool's. Two things
differ from the pool:

* The identification flight of a vehicle (``runner.identified_baseline``) is one task per
  vehicle; its result sits in Ray's object store and every learner run of that vehicle
  takes it as an argument (Ray schedules the run once it exists), instead of every worker
  process flying it again.
* A task lost with its worker or node (killed, out of memory, a machine gone) is submitted
  again, at most ``max_attempts`` times in all, and every retry is reported
  (``BackendReport.retries``; ``campaign.json`` and ``summary.json``). The retries are ours,
  not Ray's silent ``max_retries``, so that they can be counted. A run that raises is not a
  lost worker: ``runner._safe_run`` turns it into a result, as in the pool.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ground_tools.study.grid import RunSpec
from ground_tools.study.runner import (
    _error_result,
    _safe_run,
    baseline_key,
    identified_baseline,
    needs_baseline,
    warm_up,
)

LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class RayConfig:
    """Where to run: ``address`` "local" starts a Ray runtime in this process (``cpus``
    worker slots, loopback only, no dashboard); anything else joins that cluster (a
    ``ray start --head`` address HOST:PORT, or ``ray://HOST:10001``)."""

    address: str = "local"
    cpus: int = 2                           # local runtime only
    max_attempts: int = 3                   # per task, counting the first
    object_store_bytes: int = 200 * 2**20   # local runtime only: the study's data is small

    def __post_init__(self) -> None:
        if self.cpus < 1 or self.max_attempts < 1:
            raise ValueError("cpus and max_attempts must be >= 1")


@dataclass
class BackendReport:
    """What the cluster did, for campaign.json / summary.json."""

    address: str
    nodes: int = 0
    cpus: float = 0.0
    baselines: int = 0                      # identification flights, one per vehicle
    retries: list[dict[str, Any]] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)   # runs given up after max_attempts

    def as_dict(self) -> dict[str, Any]:
        return {"backend": "ray", "address": self.address, "nodes": self.nodes,
                "cpus": self.cpus, "baselines": self.baselines,
                "retried": len(self.retries), "retries": self.retries,
                "lost_to_workers": self.lost}


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def is_loopback(address: str) -> bool:
    """'local', or a HOST:PORT whose host is this machine's loopback."""
    host = address.removeprefix("ray://").rsplit(":", 1)[0].strip("[]")
    return address == "local" or host in ("localhost", "::1") or host.startswith("127.")


def _import_ray(address: str):
    # No usage reporting to the outside: the study stays on the machines it is given.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if is_loopback(address):
        # Ray replaces a loopback node address by the machine's routable one (and then
        # listens on every interface) unless it is in its single-machine mode, which this
        # variable selects on Linux too; read when ray is first imported, so it is set
        # before. With it, every Ray server of a local runtime listens on 127.0.0.1 only.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError:
        raise SystemExit("Ray is not installed: pip install -e '.[cluster]' "
                         "(docs/deployment.md)") from None
    return ray


class RayRuntime:
    """``with RayRuntime(cfg) as ray:`` connected for the block; a local runtime it
    started is shut down at the end, a cluster it joined is left running."""

    def __init__(self, config: RayConfig) -> None:
        self.config = config
        self.ray = _import_ray(config.address)
        self._owned = False

    def __enter__(self):
        ray, cfg = self.ray, self.config
        if ray.is_initialized():
            return ray
        # One core per task, as the pool (Ray also sets OMP_NUM_THREADS=1 for 1-CPU tasks).
        env = {"env_vars": {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                             "MKL_NUM_THREADS")}}
        env["env_vars"]["RAY_USAGE_STATS_ENABLED"] = "0"
        if cfg.address == "local":
            ray.init(num_cpus=cfg.cpus, include_dashboard=False,
                     _node_ip_address=LOOPBACK, object_store_memory=cfg.object_store_bytes,
                     log_to_driver=False, configure_logging=False, runtime_env=env)
        else:
            try:
                ray.init(address=cfg.address, log_to_driver=False, configure_logging=False,
                         runtime_env=env)
            except ray.exceptions.AuthenticationError as exc:
                # Ray >= 2.61 authenticates every cluster: say what to do, not a traceback.
                raise SystemExit(f"cannot join the Ray cluster at {cfg.address}: {exc} "
                                 "(docs/deployment.md, 'A cluster')") from None
            except ConnectionError as exc:
                raise SystemExit(f"cannot join the Ray cluster at {cfg.address}: {exc}") \
                    from None
        self._owned = True
        return ray

    def __exit__(self, *exc) -> None:
        if self._owned:
            self.ray.shutdown()


@functools.cache
def _remote_functions(ray):
    """The tasks, defined once per process (Ray exports them to the workers)."""

    @ray.remote(num_cpus=1, max_retries=0)
    def baseline_task(key: tuple[int, float, float, str]):
        try:
            return identified_baseline(*key)
        except Exception as exc:  # noqa: BLE001 - each run of the vehicle reports it
            import traceback

            return _BaselineFailed(f"{type(exc).__name__}: {exc}", traceback.format_exc())

    @ray.remote(num_cpus=1, max_retries=0)
    def run_task(spec: RunSpec, baseline) -> dict[str, Any]:
        if isinstance(baseline, _BaselineFailed):
            return _error_result(spec, baseline.reason, baseline.traceback)
        return _safe_run(spec, baseline)

    @ray.remote(num_cpus=1, max_retries=0)
    def warm_task(horizon: int, solver: str, settings) -> dict[str, Any]:
        return warm_up(horizon, solver, settings)

    return baseline_task, run_task, warm_task


@dataclass(frozen=True)
class _BaselineFailed:
    reason: str
    traceback: str


def _cluster_shape(ray) -> tuple[int, float]:
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return len(nodes), float(sum(n.get("Resources", {}).get("CPU", 0.0) for n in nodes))


def warm_up_nodes(ray, horizon: int, solver: str, settings=(), more=()
                  ) -> list[dict[str, Any]]:
    """The compiled problem on every node (each keeps its own cache) before the runs, so
    that no run pays for a compilation; one task pinned to each alive node per problem
    (``settings``, and the other settings pairs in ``more``: a sweep's), all at once."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    _, _, warm_task = _remote_functions(ray)
    refs = [warm_task.options(scheduling_strategy=NodeAffinitySchedulingStrategy(
        n["NodeID"], soft=False)).remote(horizon, solver, tuple(s))
        for s in dict.fromkeys([tuple(settings), *map(tuple, more)])
        for n in ray.nodes() if n.get("Alive")]
    return ray.get(refs)


def _lost_reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


def submit_baselines(ray, specs: list[RunSpec], baselines: dict | None = None) -> dict:
    """The identification flights these runs need, one Ray task per vehicle (those not in
    ``baselines`` already); key -> object reference, ``baselines`` updated in place."""
    baseline_task, _, _ = _remote_functions(ray)
    out = {} if baselines is None else baselines
    for s in specs:
        if needs_baseline(s) and baseline_key(s) not in out:
            out[baseline_key(s)] = baseline_task.remote(baseline_key(s))
    return out


def run_campaign_ray(specs: list[RunSpec], ray, config: RayConfig,
                     on_result: Callable[[dict[str, Any]], None] | None = None,
                     baselines: dict | None = None
                     ) -> tuple[list[dict[str, Any]], BackendReport]:
    """All runs as Ray tasks (``ray`` connected, see ``RayRuntime``); results in spec
    order, and what the cluster did. ``baselines``: identification flights already in
    the object store (``submit_baselines``), reused."""
    baseline_task, run_task, _ = _remote_functions(ray)
    report = BackendReport(config.address)
    report.nodes, report.cpus = _cluster_shape(ray)
    baselines = submit_baselines(ray, specs, baselines)
    base_attempts: dict[tuple, int] = {k: 1 for k in baselines}

    def baseline_ref(spec: RunSpec):
        return baselines[baseline_key(spec)] if needs_baseline(spec) else None

    # Slowest first, as the pool (the learner runs carry the learner thread).
    order = sorted(range(len(specs)), key=lambda i: (specs[i].controller != "proposed",
                                                     specs[i].form == "printed"))
    pending: dict[Any, tuple[int, int]] = {}        # ref -> (spec index, attempt)
    for i in order:
        pending[run_task.remote(specs[i], baseline_ref(specs[i]))] = (i, 1)
    report.baselines = len(baselines)
    results: dict[int, dict[str, Any]] = {}
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        ref = done[0]
        i, attempt = pending.pop(ref)
        try:
            results[i] = ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - a lost worker or node, or its baseline
            spec = specs[i]
            reason = _lost_reason(exc)
            if attempt >= config.max_attempts:
                report.lost.append(spec.run_id)
                results[i] = _error_result(spec, f"worker lost {attempt} times: {reason}")
            else:
                key = baseline_key(spec) if needs_baseline(spec) else None
                if key is not None and _failed(ray, baselines[key]):
                    base_attempts[key] += 1
                    report.retries.append({"task": f"baseline seed {key[0]}",
                                           "attempt": base_attempts[key],
                                           "reason": _lost_reason(_error_of(ray,
                                                                            baselines[key]))})
                    baselines[key] = baseline_task.remote(key)
                report.retries.append({"task": spec.run_id, "attempt": attempt + 1,
                                       "reason": reason})
                pending[run_task.remote(spec, baseline_ref(spec))] = (i, attempt + 1)
                continue
        if on_result:
            on_result(results[i])
    return [results[i] for i in range(len(specs))], report


def _error_of(ray, ref) -> BaseException | None:
    try:
        ray.get(ref, timeout=0)
    except Exception as exc:  # noqa: BLE001
        return exc
    return None


def _failed(ray, ref) -> bool:
    """A finished object reference whose task failed (a pending one has not)."""
    ready, _ = ray.wait([ref], timeout=0)
    return bool(ready) and _error_of(ray, ref) is not None
