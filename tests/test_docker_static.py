"""Static checks of docker/ (no Docker engine runs here): what the files say must hold."""

import json
import os
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml
import zenoh

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
_ROUTER_CONF = zenoh.Config.from_file(str(ROOT / "docker" / "zenoh-router.json5"))


def router(key: str):
    """A key of the router's configuration, read by Zenoh's own JSON5 parser."""
    return json.loads(_ROUTER_CONF.get_json(key))



_VAR = re.compile(r"\$\{([A-Z0-9_]+)(:-([^}]*))?\}")


def expand(text: str) -> str:
    """Compose variable substitution with the defaults (every variable must have one)."""
    def sub(m: re.Match) -> str:
        assert m.group(2), f"variable {m.group(1)} has no default and no .env defines it"
        return m.group(3)
    return _VAR.sub(sub, text)


def our_services() -> dict:
    return {n: s for n, s in COMPOSE["services"].items() if s.get("image") == "dfav:latest"}


def parse_command(cmd: list[str]):
    """Run the entry point's real argument parser on the command (no side effects)."""
    argv = [expand(a) for a in cmd]
    prog, rest = argv[0], argv[1:]
    assert prog in SCRIPTS, f"{prog} is not an entry point of pyproject.toml"
    if prog == "dfav-sim":
        from sim_bridge.cli import build_parser
        return build_parser().parse_args(rest)
    if prog == "dfav-fc":
        from dfav_fc.cli import build_parser
        return build_parser(rest).parse_args(rest)
    if prog == "dfav-gcs":
        from ground_tools.cli import build_parser
        return build_parser(rest).parse_args(rest)
    raise AssertionError(f"no parser known for {prog}")


def test_compose_parses_and_builds_our_image_from_the_dockerfile():
    assert set(COMPOSE["services"]) == {"zenoh", "sim", "fc", "viewer"}
    assert COMPOSE["services"]["zenoh"]["image"].startswith("eclipse/zenoh:")
    for name, svc in our_services().items():
        assert svc["build"]["dockerfile"] == "docker/Dockerfile", name
        assert (ROOT / "docker" / svc["build"]["context"] / "pyproject.toml").exists()


@pytest.mark.parametrize("service", ["sim", "fc", "viewer"])
def test_every_command_is_an_entry_point_with_valid_flags(service):
    args = parse_command(COMPOSE["services"][service]["command"])
    assert args is not None


def _binds(service: str) -> set[int]:
    """Container ports a service listens on, read from its own command."""
    cmd = [expand(a) for a in COMPOSE["services"][service]["command"]]
    ports = set()
    for flag in ("--bind", "--vehicle-bind", "--ground-bind", "-l", "--zenoh-listen"):
        for i, a in enumerate(cmd[:-1]):
            if a == flag and ":" in cmd[i + 1]:
                ports.add(int(cmd[i + 1].rsplit(":", 1)[1]))
    for flag in ("--web-port", "--grpc-port"):
        if flag in cmd:
            ports.add(int(cmd[cmd.index(flag) + 1]))
    if "-c" in cmd:                   # the router: its listen endpoints are in its config
        for ep in router("listen/endpoints"):
            ports.add(int(ep.rsplit(":", 1)[1]))
    return ports


def test_every_address_used_between_services_is_served_there():
    names = set(COMPOSE["services"])
    for svc in COMPOSE["services"].values():
        for arg in (expand(a) for a in svc.get("command", [])):
            for host, port in re.findall(r"(?:^|/)([a-z][a-z0-9_-]*):(\d+)$", arg):
                if host in names:
                    assert int(port) in _binds(host), f"{host}:{port} is not bound by {host}"


def test_published_ports_are_bound_and_exposed():
    exposed = {int(p.split("/")[0]) for line in DOCKERFILE.splitlines()
               if line.startswith("EXPOSE") for p in line.split()[1:]}
    for name, svc in COMPOSE["services"].items():
        for mapping in svc.get("ports", []):
            container = int(expand(mapping).split(":")[-1].split("/")[0])
            assert container in _binds(name), f"{name} publishes {container} it does not bind"
            if name != "zenoh":
                assert container in exposed, f"{container} missing from EXPOSE"


def test_dockerfile_is_slim_non_root_and_copies_what_exists():
    assert re.search(r"^FROM python:3\.1[1-9]-slim", DOCKERFILE, re.M)
    users = re.findall(r"^USER (\S+)", DOCKERFILE, re.M)
    assert users and users[-1] not in ("root", "0")
    for line in DOCKERFILE.splitlines():
        if line.startswith("COPY "):
            for src in shlex.split(line)[1:-1]:
                assert (ROOT / src).exists(), f"COPY source {src} missing"
    for cmd in ("dfav-fc", "dfav-sim", "dfav-gcs"):
        assert cmd in SCRIPTS


def test_the_bus_is_tls_with_access_control_and_the_files_are_mounted():
    """Every session on the compose bus is a TLS client with a certificate; the router
    listens on TLS only, with mutual TLS and default-deny access control (exercised for
    real in tests/test_zenoh_tls_acl.py); the mounted files exist."""
    assert all(ep.startswith("tls/") for ep in router("listen/endpoints"))
    assert router("transport/link/tls/enable_mtls") is True
    assert router("access_control/enabled") is True
    assert router("access_control/default_permission") == "deny"
    zenoh_svc = COMPOSE["services"]["zenoh"]
    assert "./zenoh-router.json5:/etc/zenoh/router.json5:ro" in zenoh_svc["volumes"]
    assert (ROOT / "docker" / "make-certs.sh").stat().st_mode & 0o111
    for name in ("fc", "viewer"):
        cmd = [expand(a) for a in COMPOSE["services"][name]["command"]]
        assert cmd[cmd.index("--zenoh-connect") + 1] == "tls/zenoh:7447", name
        sets = " ".join(cmd[i + 1] for i, a in enumerate(cmd) if a == "--zenoh-set")
        for key in ("root_ca_certificate", "connect_certificate", "connect_private_key",
                    "enable_mtls=true"):
            assert key in sets, (name, key)
        assert "./certs:/certs:ro" in COMPOSE["services"][name]["volumes"], name


def test_the_image_compiles_the_mpc_for_a_portable_target():
    """A -march=native object built on the build host would die with an illegal
    instruction on another CPU; the image compiles for the architecture's default."""
    from dfav_fc.core import codegen

    assert re.search(r"^\s*DFAV_MARCH=portable\b", DOCKERFILE, re.M)
    env = DOCKERFILE.index("DFAV_MARCH=portable")
    assert env < DOCKERFILE.index("make_loop("), "set before the build-time compile"
    old = os.environ.get("DFAV_MARCH")
    try:
        os.environ["DFAV_MARCH"] = "portable"
        assert not any(f.startswith("-march") for f in codegen.default_flags())
    finally:
        if old is None:
            os.environ.pop("DFAV_MARCH", None)
        else:
            os.environ["DFAV_MARCH"] = old


def test_the_daemon_runs_real_time_within_its_containers_rtprio_limit():
    """``fc`` asks for the deployment's SCHED_FIFO priority, and its non-root user may take
    it: the compose file's ``ulimits: rtprio`` is at least that (dfav_fc/adapters/sched.py)."""
    from dfav_fc.adapters.sched import DEPLOYMENT_PRIORITY

    fc = COMPOSE["services"]["fc"]
    argv = [expand(a) for a in fc["command"]]
    prio = int(argv[argv.index("--rt-priority") + 1])
    assert prio == DEPLOYMENT_PRIORITY
    limit = fc["ulimits"]["rtprio"]
    limit = limit["hard"] if isinstance(limit, dict) else limit
    assert int(limit) >= prio
    assert "USER" in DOCKERFILE      # why the limit, not a capability, grants it
