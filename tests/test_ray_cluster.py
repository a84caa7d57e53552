"""The study on a Ray cluster (ground_tools/study/ray_backend.py, ground_tools/sweep.py): a
real Ray head on loopback (``ray start --head``), the quick campaign through it compared
byte for byte with the local pool while one of its workers is killed, and a tiny sweep end
to end. Skipped without the [cluster] extra.

The grids are the quick campaign narrowed to one trajectory and case (the wing fault moved
into a 3 s flight) so that the whole module stays around a minute or two of CI; the full
``eval --quick`` comparison is the same code on more runs (docs/deployment.md).
"""

import contextlib
import csv
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from ground_tools.study.stats import _position_mae

pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).with_name("ray")
GRID = ["--quick", "--trajectories", "helix", "--cases", "3", "--duration", "3",
        "--fault-time", "1.5"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(token: Path | None = None) -> dict[str, str]:
    """Ray's single-machine mode (the node keeps 127.0.0.1 and listens on it only) and,
    for the head and its clients, the cluster's token (Ray >= 2.61 authenticates every
    cluster by token and ``ray start --head`` refuses to start without one)."""
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
           "RAY_USAGE_STATS_ENABLED": "0"}
    if token is not None:
        env["RAY_AUTH_TOKEN_PATH"] = str(token)
    return env


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _tree(root: int) -> dict[int, str]:
    """``root`` and every process below it (from /proc): pid -> its start time, so that a
    pid reused by someone else is never taken for one of ours."""
    parent: dict[int, tuple[int, str]] = {}
    for d in Path("/proc").iterdir():
        st = _stat(int(d.name)) if d.name.isdigit() else None
        if st:
            parent[int(d.name)] = (int(st[1]), st[19])
    out = {root: parent.get(root, (0, ""))[1]}
    grew = True
    while grew:
        new = {p: s for p, (pp, s) in parent.items() if pp in out and p not in out}
        out.update(new)
        grew = bool(new)
    return out


def _alive(pid: int, start: str) -> bool:
    st = _stat(pid)
    return st is not None and st[19] == start and st[0] != "Z"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _listening(pids: set[int]) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp*) of the TCP sockets these processes
    listen on."""
    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                link = os.readlink(fd)
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:
            continue
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:          # LISTEN
                out.append(f[1].split(":")[0])
    return out


LOOPBACK_HEX = {"0100007F", "0000000000000000FFFF00000100007F",
                "00000000000000000000000001000000"}        # 127.0.0.1, ::ffff:127.0.0.1, ::1


@pytest.fixture(scope="module")
def ray_head():
    """A Ray head on loopback with 2 CPUs and no dashboard; its whole process tree is
    stopped at the end (by the ids we started, never ``ray stop``, which would stop any
    Ray on the machine)."""
    port = _free_port()
    tmp = tempfile.mkdtemp(prefix="dfavray", dir="/tmp")   # short: Ray's socket paths
    head_log = Path(tmp) / "head.log"
    # A token of the test's own (as `ray get-auth-token --generate` makes one), never the
    # user's ~/.ray/auth_token.
    token = Path(tmp) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = _env(token)
    with open(head_log, "w") as log:
        proc = subprocess.Popen(
            [str(RAY), "start", "--head", "--block", f"--port={port}",
             "--node-ip-address=127.0.0.1", "--num-cpus=2", "--include-dashboard=false",
             "--disable-usage-stats", f"--temp-dir={tmp}"],
            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while "Ray runtime started" not in head_log.read_text():
            assert proc.poll() is None, head_log.read_text()[-3000:]
            assert time.monotonic() < deadline, "the Ray head did not start"
            time.sleep(0.5)
        yield {"address": f"127.0.0.1:{port}", "pid": proc.pid, "env": env}
    finally:
        ours = _tree(proc.pid)
        proc.send_signal(signal.SIGTERM)          # ray start --block stops its children
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and any(_alive(p, s) for p, s in ours.items()):
            time.sleep(0.5)
        for p, s in ours.items():                # what outlived the grace period
            if _alive(p, s):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p, signal.SIGKILL)
        shutil.rmtree(tmp, ignore_errors=True)


def _eval(out: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ground_tools.evaluation", *GRID,
                             "--out", str(out), *extra], cwd=ROOT, env=env or _env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_the_ray_head_listens_on_loopback_only(ray_head):
    addrs = _listening(_tree(ray_head["pid"]))
    assert addrs, "no listening socket found for the Ray head"
    assert set(addrs) <= LOOPBACK_HEX, addrs


def test_joining_without_the_clusters_token_is_a_clear_error(ray_head, tmp_path):
    """Ray >= 2.61 refuses a client without the cluster's token: eval says so and what to
    do (one line, no traceback), and writes no results."""
    env = {k: v for k, v in ray_head["env"].items() if k != "RAY_AUTH_TOKEN_PATH"}
    env["HOME"] = str(tmp_path)                  # no ~/.ray/auth_token of the user's
    proc = _eval(tmp_path / "out", "--ray", ray_head["address"], env=env)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err[-3000:]
    assert f"cannot join the Ray cluster at {ray_head['address']}" in err
    assert "auth_token" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "table2.csv").exists()


@pytest.mark.slow
def test_eval_on_ray_matches_the_local_pool_byte_for_byte_when_a_worker_dies(
        ray_head, tmp_path):
    local = _eval(tmp_path / "local", "--jobs", "2")
    out_l, err_l = local.communicate(timeout=900)
    assert local.returncode == 0, err_l[-3000:]

    proc = _eval(tmp_path / "ray", "--ray", ray_head["address"], "--ray-attempts", "3",
                 env=ray_head["env"])
    killed = None
    deadline = time.monotonic() + 600
    while proc.poll() is None and killed is None and time.monotonic() < deadline:
        for pid in _tree(ray_head["pid"]):
            if _cmdline(pid).startswith("ray::run_task"):   # a worker flying a run
                os.kill(pid, signal.SIGKILL)
                killed = pid
                break
        time.sleep(0.05)
    out_r, err_r = proc.communicate(timeout=900)
    assert proc.returncode == 0, err_r[-3000:]
    assert killed is not None, "no run task seen to kill"

    for name in ("table2.csv", "table2_late.csv"):
        assert (tmp_path / "ray" / name).read_bytes() == \
            (tmp_path / "local" / name).read_bytes(), name
    summ = json.loads((tmp_path / "ray" / "summary.json").read_text())
    backend = summ["backend"]
    assert backend["backend"] == "ray" and backend["address"] == ray_head["address"]
    assert backend["retried"] >= 1 and backend["lost_to_workers"] == []
    assert all(r["attempt"] >= 2 for r in backend["retries"])
    assert backend["baselines"] == 1               # one vehicle: one identification flight
    assert "submitted again" in err_r
    local_summ = json.loads((tmp_path / "local" / "summary.json").read_text())
    assert local_summ["rows"] == summ["rows"]
    assert local_summ["backend"] == {"backend": "pool", "jobs": 2}


@pytest.mark.slow
def test_a_tiny_sweep_end_to_end_and_its_toml_flies_the_same_in_eval(ray_head, tmp_path):
    out = tmp_path / "sweep"
    proc = subprocess.run(
        [sys.executable, "-m", "ground_tools.sweep", "--param", "q_pos=40,60",
         "--param", "terminal_radius=0.04,0.08", "--controller", "cfc",
         "--train-seeds", "0", "--test-seeds", "1", "--quick", "--duration", "3",
         "--fault-time", "1.5", "--ray", ray_head["address"], "--out", str(out)],
        capture_output=True, text=True, timeout=900, cwd=ROOT, env=ray_head["env"])
    assert proc.returncode == 0, proc.stderr[-3000:]

    with open(out / "trials.csv") as f:
        trials = list(csv.DictReader(f))
    assert [(float(t["q_pos"]), float(t["terminal_radius"])) for t in trials] == [
        (40.0, 0.04), (40.0, 0.08), (60.0, 0.04), (60.0, 0.08)]
    assert all(float(t["objective_m"]) > 0 and t["error"] == "" for t in trials)
    meta = json.loads((out / "sweep.json").read_text())
    best = min(trials, key=lambda t: (float(t["objective_m"]), int(t["trial"])))
    assert meta["best"] == {"q_pos": float(best["q_pos"]),
                            "terminal_radius": float(best["terminal_radius"])}
    fig = meta["figures"]
    assert fig["train_best_m"] == float(best["objective_m"]) <= fig["train_default_m"]
    # Trial 0 is the defaults: flown by Tune with the settings spelled out, and again
    # without any, it is the same flight.
    assert float(trials[0]["objective_m"]) == fig["train_default_m"]
    for key in ("q_pos", "terminal_radius"):
        assert (out / f"objective_{key}.png").stat().st_size > 0
    with open(out / "heldout.csv") as f:
        held = {r["config"]: r for r in csv.DictReader(f)}
    assert set(held) == {"best", "default"} and all(r["seed"] == "1" for r in held.values())
    assert float(held["best"]["objective_m"]) == fig["test_best_m"]

    # best.toml: a dfav-fc run config ...
    import argparse

    from dfav_fc.daemon import build_config, resolve_options

    cfg = build_config(resolve_options(argparse.Namespace(config=str(out / "best.toml"))))
    assert cfg.controller_config.kind == "cfc"
    assert cfg.controller_config.mpc.q_diag[:3] == (meta["best"]["q_pos"],) * 3
    assert cfg.controller_config.terminal_radius == meta["best"]["terminal_radius"]
    # ... and an eval config: the held-out run flown again gives the sweep's figure.
    ev = subprocess.run(
        [sys.executable, "-m", "ground_tools.evaluation", *GRID, "--controllers", "cfc",
         "--seeds", "1-1", "--jobs", "1", "--config", str(out / "best.toml"),
         "--out", str(tmp_path / "eval")],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert ev.returncode == 0, ev.stderr[-3000:]
    assert "not used by the study: controller" in ev.stderr
    run = json.loads(next((tmp_path / "eval" / "runs").glob("*.json")).read_text())
    assert _position_mae(run) == float(held["best"]["pos_mae_m"])
