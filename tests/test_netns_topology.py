"""The compose deployment's topology across hosts, built from Linux network namespaces.

``docker/compose.yaml`` puts the virtual vehicle, the daemon, a Zenoh router and the ground
on one network, finding each other by name. Docker's engine does not run here, so this test
builds the same topology: four network namespaces (sim, fc, zenoh, ground) on a veth bridge,
each with its own ``/etc/hosts`` (``ip netns exec`` bind-mounts ``/etc/netns/NAME/hosts``),
and starts the same commands as the compose services, host names and all. The ground flies
with ``dfav-gcs`` (pymavlink) over the daemon's ground link, and a bus session in the
ground namespace (the viewer's place) sees the daemon's telemetry through the router.

Needs root and ``ip netns``; skips with the reason otherwise. ``make netns`` runs it alone.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUBNET = "10.213.77"
HOSTS = {"sim": 2, "fc": 3, "zenoh": 4, "ground": 5}


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def _netns_available() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    probe = f"dfvprobe{secrets.token_hex(2)}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class Topology:
    """Namespaces on a bridge; ``run``/``spawn`` execute inside one of them."""

    def __init__(self) -> None:
        tag = secrets.token_hex(2)
        self.bridge = f"dfvbr{tag}"
        self.ns = {h: f"dfv-{h}-{tag}" for h in HOSTS}
        self.procs: list[subprocess.Popen] = []
        self.logs: dict[str, Path] = {}

    def up(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        _ip("link", "add", self.bridge, "type", "bridge")
        _ip("link", "set", self.bridge, "up")
        hosts = "127.0.0.1 localhost\n" + "".join(f"{SUBNET}.{n} {h}\n"
                                                  for h, n in HOSTS.items())
        for i, (host, ns) in enumerate(self.ns.items()):
            _ip("netns", "add", ns)
            etc = Path("/etc/netns") / ns
            etc.mkdir(parents=True, exist_ok=True)
            (etc / "hosts").write_text(hosts)
            outer, inner = f"{self.bridge}o{i}", f"{self.bridge}i{i}"
            _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
            _ip("link", "set", outer, "master", self.bridge)
            _ip("link", "set", outer, "up")
            _ip("link", "set", inner, "netns", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{SUBNET}.{HOSTS[host]}/24", "dev", inner)
            _ip("-n", ns, "link", "set", inner, "up")

    def down(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for ns in self.ns.values():
            _ip("netns", "del", ns, check=False)
            shutil.rmtree(Path("/etc/netns") / ns, ignore_errors=True)
        _ip("link", "del", self.bridge, check=False)   # the veths went with their netns

    def _cmd(self, host: str, cmd: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *cmd]

    def spawn(self, host: str, name: str, cmd: list[str]) -> subprocess.Popen:
        log = self.log_dir / f"{name}.log"
        self.logs[name] = log
        f = open(log, "w")   # noqa: SIM115 - the child keeps it
        p = subprocess.Popen(self._cmd(host, cmd), cwd=REPO, stdout=f, stderr=subprocess.STDOUT,
                             env={**os.environ, "HOME": str(self.log_dir)})
        self.procs.append(p)
        return p

    def run(self, host: str, cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
        return subprocess.run(self._cmd(host, cmd), cwd=REPO, capture_output=True, text=True,
                              timeout=timeout, env={**os.environ, "HOME": str(self.log_dir)})

    def all_logs(self) -> str:
        return "\n".join(f"--- {n}\n{p.read_text()[-2500:]}" for n, p in self.logs.items()
                         if p.exists())


ROUTER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("listen/endpoints", '["tcp/0.0.0.0:7447"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
print("router up", flush=True)
while True:
    time.sleep(1)
"""

VIEWER = """
import json, sys, time
from dfav_fc.adapters.zenoh_bus import Bus, BusConfig
seen = []
with Bus(BusConfig(mode="client", listen=(), connect=("tcp/zenoh:7447",)), "viewer") as bus:
    bus.subscribe("state", lambda m: seen.append(m.t_us), "dfav1")
    t_end = time.monotonic() + float(sys.argv[1])
    while time.monotonic() < t_end and len(seen) < 20:
        time.sleep(0.1)
print(json.dumps({"states": len(seen)}))
"""


def _gcs(topo: Topology, *args: str) -> dict:
    r = topo.run("ground", [sys.executable, "-m", "ground_tools.cli", *args, "--json",
                            "--connect", "udpout:fc:14580", "--timeout", "20"], timeout=300)
    assert r.returncode == 0, r.stderr + topo.all_logs()
    return json.loads(r.stdout)


def test_compose_topology_across_namespaces_flies(tmp_path):
    why = _netns_available()
    if why:
        pytest.skip(why)
    topo = Topology()
    try:
        topo.up(tmp_path)
        py = sys.executable
        topo.spawn("zenoh", "zenoh", [py, "-c", ROUTER])
        # The compose services' commands (docker/compose.yaml), lockstep for speed.
        topo.spawn("sim", "sim", [py, "-m", "sim_bridge.cli", "run", "--clock", "lockstep",
                                  "--start", "ground", "--bind", "0.0.0.0:14560",
                                  "--peer", "fc:14561"])
        topo.spawn("fc", "fc", [py, "-m", "dfav_fc.cli", "run", "--clock", "lockstep",
                                "--vehicle-bind", "0.0.0.0:14561", "--vehicle", "sim:14560",
                                "--ground-bind", "0.0.0.0:14580", "--vehicle-id", "dfav1",
                                "--zenoh-connect", "tcp/zenoh:7447"])
        assert _gcs(topo, "arm")["armed"] is True
        up = _gcs(topo, "takeoff", "--alt", "3", "--wait", "120")
        assert abs(up["reached_alt_m"] - 3.0) <= 0.3, up
        # The viewer's side of the bus, in the ground namespace, through the router.
        r = topo.run("ground", [py, "-c", VIEWER, "30"], timeout=60)
        assert r.returncode == 0, r.stderr + topo.all_logs()
        assert json.loads(r.stdout.strip().splitlines()[-1])["states"] >= 20, topo.all_logs()
        assert _gcs(topo, "land", "--wait", "120")["landed"] is True
    finally:
        topo.down()
    time.sleep(0.1)
    left = _ip("netns", "list").stdout
    assert not any(ns in left for ns in topo.ns.values()), left
