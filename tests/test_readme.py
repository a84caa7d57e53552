"""The README and the docs work as written: a newcomer's walk-through, run as a test.

The commands are not copied into this file: they are read from the markdown (the README's
quick start and command table, the workflow blocks of docs/learner.md and
docs/deployment.md), so a command that changes in the docs without this test following
fails here. Each one runs as written, with one explicit change: the address flags that put
it on this test's free loopback ports (``on_free_ports``), and placeholders (``DIR``,
``NAME``, ...) replaced by the values in ``PLACEHOLDERS``. Each is then checked against what
its row says (the vehicle is on the ground, climbs after ``takeoff``, ``goto`` arrives, ...).

What does not run here, and why, is said where it is skipped: ``make test`` (it is what runs
this), the benches and the study (minutes; ``make bench`` writes the figures, whose table is
checked against the results file here), the Docker/compose topology (no engine here).
"""

from __future__ import annotations

import ast
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import free_port

from ground_tools.client import GroundClient
from ground_tools.launcher import free_udp_port, free_udp_ports

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
PROGRAMS = ("dfav-sim", "dfav-fc", "dfav-gcs")
ENTRY = {"dfav-sim": "sim_bridge.cli", "dfav-fc": "dfav_fc.cli", "dfav-gcs": "ground_tools.cli"}
# Wall-clock bounds: they only bound a hang (a fresh machine compiles the MPC first, ~20 s).
START_S, FLIGHT_S = 240.0, 120.0
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


# ---------------------------------------------------------------------- markdown
def section(md: str, heading: str) -> str:
    """The text under ``## heading`` up to the next heading of the same level."""
    m = re.search(rf"^## {re.escape(heading)}\s*$", md, re.M)
    assert m, f"no '## {heading}' section"
    nxt = re.search(r"^## ", md[m.end():], re.M)
    return md[m.end(): m.end() + nxt.start()] if nxt else md[m.end():]


def fenced_blocks(md: str) -> list[str]:
    return re.findall(r"^```[a-z0-9]*\n(.*?)^```", md, re.M | re.S)


def table_rows(md: str) -> list[list[str]]:
    """Cells of every markdown table row (header and rule rows dropped); ``\\|`` kept."""
    rows = []
    for line in md.splitlines():
        if not line.startswith("|") or re.match(r"^\|[-| ]+\|$", line):
            continue
        cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows.append(cells)
    return rows[1:] if rows else rows


def commands_in_cell(cell: str) -> list[str]:
    """`dfav-gcs arm` / `takeoff --alt 5` -> ['dfav-gcs arm', 'dfav-gcs takeoff --alt 5']."""
    spans = re.findall(r"`([^`]+)`", cell)
    out, prog = [], None
    for s in spans:
        first = s.split()[0]
        if first in PROGRAMS:
            prog = first
            out.append(s)
        else:
            assert prog is not None, f"{s!r} in {cell!r} has no program"
            out.append(f"{prog} {s}")
    return out


def shell_commands(block: str) -> list[str]:
    """The command lines of a shell block: comments, '&' and line continuations handled."""
    text = block.replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip().rstrip("&").strip()
        if line:
            out.append(line)
    return out


def readme_commands() -> dict[str, list[str]]:
    """README command table: the command cell as written -> the commands in it."""
    rows = table_rows(section(README.read_text(), "Commands"))
    return {row[0]: commands_in_cell(row[0]) for row in rows}


# ---------------------------------------------------------------------- running them
PLACEHOLDERS = {"NAME": "MPC_LAND_SPEED", "VALUE": "1.5"}


def argv_of(command: str, **subst: str) -> list[str]:
    """shlex-split, placeholders replaced (``PLACEHOLDERS`` and ``subst``, whole tokens)."""
    table = {**PLACEHOLDERS, **subst}
    return [table.get(tok, tok) for tok in shlex.split(command)]


def on_free_ports(argv: list[str], ports: dict[str, int]) -> list[str]:
    """The one change made to a documented command: the address flags that put it on this
    test's free loopback ports (the docs' commands use the default ports)."""
    prog, sub = argv[0], argv[1] if len(argv) > 1 else ""
    if prog == "dfav-sim" and sub == "run":
        extra = ["--bind", f"127.0.0.1:{ports['sim']}", "--peer", f"127.0.0.1:{ports['fc']}"]
    elif prog == "dfav-fc" and sub == "run":
        extra = ["--vehicle-bind", f"127.0.0.1:{ports['fc']}",
                 "--vehicle", f"127.0.0.1:{ports['sim']}",
                 "--ground-bind", f"127.0.0.1:{ports['ground']}",
                 "--zenoh-port", str(ports["zenoh"])]
    elif (prog, sub) in (("dfav-fc", "learner"), ("dfav-gcs", "view")):
        extra = ["--zenoh-port", str(ports["zenoh"])]
    elif prog == "dfav-gcs" and sub == "status" and "--watch" in argv:
        extra = ["--connect", f"udpout:127.0.0.1:{ports['ground']}",
                 "--zenoh-port", str(ports["zenoh"])]
    elif prog == "dfav-gcs":
        extra = ["--connect", f"udpout:127.0.0.1:{ports['ground']}"]
    else:
        extra = []
    return argv + extra


def new_ports() -> dict[str, int]:
    sim, fc, ground = free_udp_ports(3)   # distinct: released one by one they once were not
    return {"sim": sim, "fc": fc, "ground": ground, "zenoh": free_port()}


def executable(argv: list[str]) -> list[str]:
    """The installed entry point of this environment (as a user's shell finds it)."""
    exe = Path(sys.executable).parent / argv[0]
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", ENTRY[argv[0]]]
    return head + argv[1:]


def run(argv: list[str], timeout_s: float = FLIGHT_S, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(executable(argv), capture_output=True, text=True, timeout=timeout_s,
                          cwd=kw.pop("cwd", REPO), **kw)


class Background:
    """A documented command in the background; its output lines kept and waited for."""

    def __init__(self, argv: list[str], **kw) -> None:
        self.argv = argv
        self.lines: list[str] = []
        self.proc = subprocess.Popen(executable(argv), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, cwd=REPO, **kw)
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(ANSI.sub("", line.rstrip("\n")))

    def wait_for(self, pattern: str, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in list(self.lines):
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None and not self._t.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{pattern!r} not seen from {self.argv}:\n" + self.tail())

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.lines[-n:])

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._t.join(5)
        return self.proc.returncode


def json_after(lines: list[str], prefix: str) -> dict:
    """The JSON of the last line that starts with ``prefix`` ('{': a bare JSON line)."""
    for line in reversed(lines):
        if line.startswith(prefix):
            return json.loads(line if prefix == "{" else line[len(prefix):])
    raise AssertionError(f"no {prefix!r} line")


def kv(stdout: str) -> dict[str, str]:
    """``dfav-gcs``'s plain output: 'key=value key=value'."""
    return dict(tok.split("=", 1) for tok in stdout.split() if "=" in tok)


class Probe:
    """Where the vehicle is and what it does: this test's own ground station (GroundClient),
    a check, not a documented command."""

    def __init__(self, ports: dict[str, int]) -> None:
        self.gcs = GroundClient(("127.0.0.1", ports["ground"]))

    def __call__(self, timeout_s: float = 60.0) -> dict:
        """The state from a HEARTBEAT and a LOCAL_POSITION_NED received from now on."""
        while self.gcs.poll(0.0):      # what arrived before now describes the past
            pass
        got: dict = {}
        end = time.monotonic() + timeout_s
        while len(got) < 2 and time.monotonic() < end:
            for m in self.gcs.poll(0.1):
                if m.get_type() in ("HEARTBEAT", "LOCAL_POSITION_NED") and \
                        m.get_srcComponent() == 1:
                    got[m.get_type()] = m
        hb, pos = got.get("HEARTBEAT"), got.get("LOCAL_POSITION_NED")
        out: dict = {}
        if hb is not None:
            out["armed"] = bool(hb.base_mode & 128)
            out["custom_mode"] = int(hb.custom_mode)
        if pos is not None:
            out["pos_ned_m"] = [pos.x, pos.y, pos.z]
        return out

    def wait(self, pred, timeout_s: float = FLIGHT_S) -> dict:
        end = time.monotonic() + timeout_s
        st = self()
        while not pred(st) and time.monotonic() < end:
            st = self()
        assert pred(st), st
        return st

    def close(self) -> None:
        self.gcs.close()


def gcs(command: str, ports: dict[str, int], **subst: str) -> subprocess.CompletedProcess:
    res = run(on_free_ports(argv_of(command, **subst), ports))
    assert res.returncode == 0, f"{command}: exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res


# ---------------------------------------------------------------------- the README
# Every command cell of the README's table, as written, and where this file runs it. A row
# that changes, appears or goes fails here until this table follows.
TABLE = {
    "`dfav-sim trim --json`": "test_readme_walkthrough",
    "`dfav-sim run --case 3 --clock lockstep`": "test_readme_walkthrough",
    "`dfav-sim identify --seed 0 --registry DIR`": "test_learner_md_identify_then_fly",
    "`dfav-fc run`": "test_readme_walkthrough",
    "`dfav-fc run --learner external` / `dfav-fc learner --vehicle-id dfav1`":
        "test_readme_external_learner",
    "`dfav-gcs arm` / `takeoff --alt 5 --wait 60` / `goto 3 -2 -5` / `fly helix` / `land`":
        "test_readme_walkthrough",
    "`dfav-gcs status --watch`": "test_readme_walkthrough",
    "`dfav-gcs params list` / `params get NAME` / `params set NAME VALUE`":
        "test_readme_walkthrough",
    "`dfav-gcs view [--save FILE.rrd] [--serve]`": "test_readme_walkthrough",
    "`dfav-gcs demo [--vehicles N] [--quick] [--timeout S]`":
        "parsed here; the quick start's make demo flies it (test_quick_start_make_demo), "
        "tests/test_demo.py --quick, tests/test_fleet.py --vehicles 3",
    "`dfav-gcs eval [--quick] [--controllers ...] [--draw flyable|any]`":
        "parsed here; flown by tests/test_evaluation.py (the study itself takes hours)",
    "`dfav-gcs eval --ray local` / `eval --ray ADDRESS` / `eval --config FILE.toml`":
        "parsed here; flown on a local Ray head by tests/test_ray_cluster.py",
    "`dfav-gcs sweep --param q_pos=20,40,80 --param q_vel=2,4,8 --train-seeds 0-4 "
    "--test-seeds 100-104`":
        "parsed here; a 2 x 2 sweep end to end in tests/test_ray_cluster.py",
    "`dfav-fc bench mpc|learner|link|sim [--json]`":
        "parsed here; minutes of measuring (make bench), its figures checked below",
}


def test_the_readme_command_table_is_the_one_this_test_walks_through():
    cells = readme_commands()
    assert list(cells) == list(TABLE), (
        "README.md's command table changed: make tests/test_readme.py run the new commands "
        f"(TABLE). README: {list(cells)}")


def parse(argv: list[str]):
    """The entry point's real argument parser on a documented command line."""
    prog, rest = argv[0], argv[1:]
    if argv[:3] == ["python", "-m", "ground_tools.evaluation"]:
        import argparse

        from ground_tools import evaluation
        p = argparse.ArgumentParser(prog="python -m ground_tools.evaluation", exit_on_error=False)
        evaluation.add_arguments(p)
        return p.parse_args(argv[3:])
    if prog == "dfav-sim":
        from sim_bridge.cli import build_parser
        return build_parser().parse_args(rest)
    if prog == "dfav-fc":
        from dfav_fc.cli import build_parser
        return build_parser(rest).parse_args(rest)
    from ground_tools.cli import build_parser
    return build_parser(rest).parse_args(rest)


def optional_variants(command: str) -> list[str]:
    """'a [--x X] [--y|--z]' -> 'a', 'a --x X', 'a --y', 'a --z'; 'p a|b' -> 'p a', 'p b'."""
    words = re.sub(r"\s*\[[^\]]*\]", "", command).split(" ")
    out = [" ".join(words[:-1] + [alt]) for alt in words[-1].split("|")]
    base = out[0]
    for opt in re.findall(r"\[([^\]]*)\]", command):
        if opt.strip() == "--controllers ...":
            out.append(f"{base} --controllers proposed cfc")
            continue
        flag, *arg = opt.split(" ", 1)
        if arg and "|" in arg[0]:
            out += [f"{base} {flag} {a}" for a in arg[0].split("|")]
        else:
            out.append(f"{base} {opt}")
    return out


@pytest.mark.parametrize("cell", [c for c, where in TABLE.items() if where.startswith("parsed")])
def test_commands_that_take_minutes_parse_as_written(cell):
    subst = {"N": "3", "S": "60"}
    for command in commands_in_cell(cell):
        for variant in optional_variants(command):
            parse(argv_of(variant, **subst))


@pytest.fixture(scope="module")
def make_demo(tmp_path_factory):
    """The quick start's ``make demo``, started in the background by the first test that
    asks for it and read by test_quick_start_...: it flies in lockstep, so the flights
    beside it change none of its numbers, and the two lockstep pairs share the cores."""
    if not (REPO / ".venv" / ".installed").exists():
        yield None          # make demo would create .venv first: see the quick-start test
        return
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    logs = tmp_path_factory.mktemp("make-demo")
    out, err = open(logs / "out", "w+"), open(logs / "err", "w+")   # noqa: SIM115
    proc = subprocess.Popen(["make", "demo"], cwd=REPO, stdout=out, stderr=err, text=True,
                            env=env, start_new_session=True)
    proc.out, proc.err = out, err
    yield proc
    if proc.poll() is None:          # not waited for (a test failed or was deselected)
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    out.close()
    err.close()


def test_readme_walkthrough(tmp_path, make_demo):
    """Trim; the virtual vehicle and the daemon as the table gives them; every ground
    script in its order, checked against what its row says; the live views."""
    cmds = readme_commands()
    (trim,) = cmds["`dfav-sim trim --json`"]
    res = run(argv_of(trim), 120)
    assert res.returncode == 0, res.stderr
    hover = json.loads(res.stdout)
    assert abs(hover["thrust_n"] - 15.68) < 1e-6 and hover["speed_m_s"] == 0.0
    res = run(argv_of(trim) + ["--speed", "10"], 120)      # the row's "(--speed 10: ...)"
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["speed_m_s"] == pytest.approx(10.0)

    ports = new_ports()
    (sim_cmd,) = cmds["`dfav-sim run --case 3 --clock lockstep`"]
    (fc_cmd,) = cmds["`dfav-fc run`"]
    arm, takeoff, goto, fly, land = cmds[
        "`dfav-gcs arm` / `takeoff --alt 5 --wait 60` / `goto 3 -2 -5` / `fly helix` / `land`"]
    (watch,) = cmds["`dfav-gcs status --watch`"]
    plist, pget, pset = cmds["`dfav-gcs params list` / `params get NAME` / "
                             "`params set NAME VALUE`"]
    (view,) = cmds["`dfav-gcs view [--save FILE.rrd] [--serve]`"]
    rrd = tmp_path / "flight.rrd"

    fc = Background(on_free_ports(argv_of(fc_cmd), ports))
    sim = viewer = probe = w = None
    try:
        ready = fc.wait_for(r"dfav-fc run: ready", START_S)
        assert f"vehicle link 127.0.0.1:{ports['fc']}" in ready
        assert f"ground link 127.0.0.1:{ports['ground']}" in ready
        assert "controller learned-dob" in ready
        assert "learner builtin in a process (models apply)" in ready
        sim = Background(on_free_ports(argv_of(sim_cmd), ports))
        line = sim.wait_for(r"dfav-sim run: case", 60)
        assert "case 3" in line and "start ground" in line, line

        # arm: the vehicle reports a state, stands on the ground, and arms
        probe = Probe(ports)
        st = probe.wait(lambda s: "pos_ned_m" in s and "armed" in s, 60)
        assert abs(st["pos_ned_m"][2]) < 0.05 and not st["armed"], st
        res = gcs(arm, ports)
        assert kv(res.stdout) == {"armed": "True"}
        assert probe()["armed"]

        # takeoff --alt 5 --wait 60: climbs to 5 m and says so
        res = gcs(takeoff, ports)
        assert abs(float(kv(res.stdout)["reached_alt_m"]) - 5.0) <= 0.3, res.stdout
        st = probe()
        assert abs(st["pos_ned_m"][2] + 5.0) < 0.5, st

        # status --watch: the live view, with the bus's controller mode (FORCE_COLOR: rich
        # draws its live frames as on a terminal, not only the last one at exit)
        w = Background(on_free_ports(argv_of(watch), ports),
                       env={**os.environ, "FORCE_COLOR": "1"})
        w.wait_for(r"controller\W+(mpc|lqr)\b", 60)
        # the flying model's version (the learner's, applied by default: case 3 has wind)
        w.wait_for(r"model version\W+\d+\b", 10)
        assert w.stop() == 0, w.tail()
        text = "\n".join(w.lines)
        for row in ("mode", "armed", "position NED (m)", "speed (m/s)", "health"):
            assert row in text, text
        assert "ARMED" in text and re.search(r"mode\W+HOLD", text), text

        # exit code 5 of the table (not reached in time): goto with a wait too short for it
        late = run(on_free_ports(argv_of(goto) + ["--wait", "0.05"], ports))
        assert late.returncode == 5, late.stderr

        # goto 3 -2 -5: arrives there (the command waits for it)
        res = gcs(goto, ports)
        st = probe()
        assert math.dist(st["pos_ned_m"], (3.0, -2.0, -5.0)) < 0.3, (st, res.stdout)

        # view --save FILE.rrd: records the bus while the helix is flown
        (save,) = [v for v in optional_variants(view) if "--save" in v]
        viewer = Background(on_free_ports(argv_of(save, **{"FILE.rrd": str(rrd)}), ports))
        viewer.wait_for(r"dfav-gcs view: ready", 60)

        # fly helix: flies it to the end, then holds
        res = gcs(fly, ports)
        assert "finished" in res.stdout + res.stderr, res.stdout + res.stderr
        st = probe()
        assert st["armed"] and st["custom_mode"] == (4 << 16 | 3 << 24), st   # HOLD

        assert viewer.stop() == 0, viewer.tail()
        viewer = None
        assert rrd.exists() and rrd.stat().st_size > 10_000

        # params list / get NAME / set NAME VALUE (NAME, VALUE: PLACEHOLDERS)
        res = gcs(plist, ports)
        assert re.search(r"MIS_TAKEOFF_ALT\s+2\.5\s+m", res.stdout), res.stdout
        assert "MPC_LAND_SPEED" in gcs(pget, ports).stdout
        gcs(pset, ports)
        assert re.search(r"MPC_LAND_SPEED\s+1\.5\b", gcs(pget, ports).stdout)

        # land: lands and disarms; then exit codes 4 (refused) and 3 (no vehicle answers)
        gcs(land, ports)
        st = probe.wait(lambda s: not s["armed"])
        assert abs(st["pos_ned_m"][2]) < 0.2, st
        refused = run(on_free_ports(argv_of(takeoff), ports))
        assert refused.returncode == 4 and "DENIED" in refused.stderr, refused.stderr
        nobody = run(argv_of(arm) + ["--connect", f"udpout:127.0.0.1:{free_udp_port()}",
                                     "--timeout", "1"])
        assert nobody.returncode == 3, nobody.stderr
    finally:
        for p in (w, viewer, sim):        # a failed wait must not leave them running
            if p is not None:
                p.stop()
        if probe is not None:
            probe.close()
        code = fc.stop()
    assert code == 0, fc.tail()
    stats = json_after(fc.lines, "dfav-fc stats: ")
    assert stats["actuator_bounds_violations"] == 0


@pytest.mark.slow
def test_readme_external_learner():
    """`dfav-fc run --learner external` + `dfav-fc learner --vehicle-id dfav1`: the learner
    process gets the daemon's measurements and learns a model (the thread's job)."""
    cmds = readme_commands()
    fc_cmd, learner_cmd = cmds[
        "`dfav-fc run --learner external` / `dfav-fc learner --vehicle-id dfav1`"]
    (sim_cmd,) = cmds["`dfav-sim run --case 3 --clock lockstep`"]
    from dfav_fc.adapters.zenoh_bus import Bus, BusConfig

    ports = new_ports()
    fc = Background(on_free_ports(argv_of(fc_cmd), ports))
    sim = learner = None
    models: list[int] = []
    try:
        assert "learner external (models apply)" in fc.wait_for("dfav-fc run: ready", START_S)
        learner = Background(on_free_ports(argv_of(learner_cmd), ports))
        learner.wait_for(r"dfav-fc learner: ready vehicle=dfav1", 60)
        sim = Background(on_free_ports(argv_of(sim_cmd), ports))
        with Bus(BusConfig.spoke(ports["zenoh"]), "readme-test") as bus:
            bus.subscribe("model", lambda m: models.append(m.version), "dfav1")
            first = Probe(ports)
            first.wait(lambda s: "pos_ned_m" in s, 60)
            first.close()
            gcs("dfav-gcs arm", ports)
            gcs("dfav-gcs takeoff --alt 3 --wait 60", ports)
            # its baseline after 800 samples (8 s of flight at 100 Hz), published
            t_end = time.monotonic() + FLIGHT_S
            while not models and time.monotonic() < t_end:
                time.sleep(0.2)
        assert learner.stop() == 0, learner.tail()
        out = json_after(learner.lines, "{")
        learner = None
    finally:
        for p in (learner, sim):
            if p is not None:
                p.stop()
        fc.stop()
    assert models and min(models) >= 1, models
    assert out["input"]["measurements"] >= 400, out
    assert out["learner"]["current_version"] >= 1, out


# ---------------------------------------------------------------------- quick start
def test_quick_start_has_the_two_commands_and_make_demo_does_what_it_says(make_demo):
    """``make demo`` (as written, headless): flies the helix from the ground, prints a
    tracking summary, records results/demo/demo.rrd without a display, stops everything.
    ``make test`` is what runs this file."""
    block = fenced_blocks(section(README.read_text(), "Quick start"))[0]
    assert shell_commands(block) == ["make demo", "make test"]
    if make_demo is None:
        pytest.skip("make demo would create .venv first; run the suite through make test")
    make_demo.wait(900)
    make_demo.out.seek(0)
    make_demo.err.seek(0)
    out, err = make_demo.out.read(), make_demo.err.read()
    assert make_demo.returncode == 0, out[-3000:] + err[-3000:]
    assert "demo: case 3, learned-dob controller, helix (feasible)" in out, out
    assert re.search(r"position MAE north [\d.]+ cm, east [\d.]+ cm, down [\d.]+ cm", out), out
    assert "model updates flown:" in out and "time per control action" in out, out
    rrd = REPO / "results" / "demo" / "demo.rrd"
    assert "recording: results/demo/demo.rrd" in out and rrd.stat().st_size > 10_000
    assert re.search(r"demo: stopped \d+ processes", out + err), out + err
    left = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if "results/demo/" in cmd and int(pid) != os.getpid():
            left.append(cmd)
    assert left == [], left


# ---------------------------------------------------------------------- docs/learner.md
@pytest.mark.slow
def test_learner_md_identify_then_fly(tmp_path):
    """docs/learner.md's workflow, three commands as written (registry dir: tmp_path):
    identify, the same vehicle on UDP, the daemon flying the identified model from its
    first control step. Also the README's identify row (the same command)."""
    from dfav_fc.adapters.zenoh_bus import Bus, BusConfig

    md = (REPO / "docs" / "learner.md").read_text()
    (block,) = [b for b in fenced_blocks(md) if "dfav-sim identify" in b]
    identify, sim_cmd, fc_cmd = shell_commands(block)
    assert identify in readme_commands()["`dfav-sim identify --seed 0 --registry DIR`"][0] \
        .replace("DIR", "/tmp/dfav-reg")
    reg = {"/tmp/dfav-reg": str(tmp_path / "reg")}
    res = run(argv_of(identify, **reg), 300)
    assert res.returncode == 0, res.stderr
    assert "accepted" in res.stdout and "stored as version 1" in res.stdout, res.stdout

    ports = new_ports()
    fc = Background(on_free_ports(argv_of(fc_cmd, **reg), ports))
    sim = None
    versions: list[int] = []
    try:
        ready = fc.wait_for("dfav-fc run: ready", START_S)
        assert "learner builtin in a process (models apply; resumed v1)" in ready, ready
        sim = Background(on_free_ports(argv_of(sim_cmd), ports))
        assert "case 1" in sim.wait_for("dfav-sim run: case", 60)
        with Bus(BusConfig.spoke(ports["zenoh"]), "readme-test") as bus:
            bus.subscribe("diagnostics", lambda m: versions.append(m.model_version), "dfav1")
            first = Probe(ports)
            first.wait(lambda s: "pos_ned_m" in s, 60)
            first.close()
            gcs("dfav-gcs arm", ports)
            gcs("dfav-gcs takeoff --alt 3 --wait 60", ports)
            t_end = time.monotonic() + 30
            while len(versions) < 40 and time.monotonic() < t_end:
                time.sleep(0.1)
    finally:
        if sim is not None:
            sim.stop()
        code = fc.stop()
    assert code == 0, fc.tail()
    # the identified model from the first control step on, then the learner's updates of it
    assert len(versions) >= 40 and versions[0] == 1 and min(versions) >= 1, versions[:50]


# ---------------------------------------------------------------------- docs/deployment.md
def _string_literals(path: Path, func: str) -> list[str]:
    tree = ast.parse(path.read_text())
    fn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == func)
    return [n.value for n in ast.walk(fn) if isinstance(n, ast.Constant)
            and isinstance(n.value, str)]


def test_deployment_md_fleet_demo_is_what_the_fleet_test_flies():
    """The loopback fleet of docs/deployment.md is flown by tests/test_fleet.py (three
    vehicles on two cores take minutes): its command is the documented one plus only
    --case 0 and its own --zenoh-port and --out."""
    md = section((REPO / "docs" / "deployment.md").read_text(), "A fleet on one machine (loopback)")
    (command,) = shell_commands(fenced_blocks(md)[0])
    argv = shlex.split(command)
    parse(argv)
    lits = _string_literals(REPO / "tests" / "test_fleet.py",
                            "test_three_vehicles_fly_concurrently_on_separate_topics")
    i = lits.index("demo")
    flown = [a for a in lits[i:] if a.startswith("-") or not a.startswith(" ")]
    extra = [a for a in flown[: len(flown)] if a not in argv[1:]]
    assert all(a in flown for a in argv[1:]), (argv, flown)
    assert {a for a in extra if a.startswith("--")} <= {"--case", "--zenoh-port", "--out"}


# ---------------------------------------------------------------------- every doc command
def documented_commands() -> list[tuple[str, str]]:
    """(file, command) of every dfav-* (and ``python -m ground_tools.evaluation``) line in a
    fenced block of README.md and docs/*.md."""
    out = []
    for path in [README, *DOCS]:
        for block in fenced_blocks(path.read_text()):
            for line in shell_commands(block):
                toks = line.split()
                while toks and re.match(r"^[A-Z_]+=", toks[0]):     # VAR=value prefixes
                    toks.pop(0)
                study = toks[:3] == ["python", "-m", "ground_tools.evaluation"]
                if toks and (toks[0] in PROGRAMS or study) and "<--" not in line \
                        and "-->" not in line:
                    out.append((path.name, " ".join(toks)))
    return out


@pytest.mark.parametrize("where, command", documented_commands())
def test_every_documented_command_line_parses(where, command):
    """Flags that exist, values the parsers take: run through each entry point's parser
    (``...`` stands for the flags of the text around it and is dropped)."""
    parse([t for t in shlex.split(command) if t != "..."])


# ---------------------------------------------------------------------- links and figures
def _slug(heading: str) -> str:
    s = heading.strip().lower().replace("`", "")
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def test_links_and_references_in_the_docs_resolve():
    """Relative links (and their #anchors), and every tests/...::name the docs cite."""
    bad = []
    for path in [README, *DOCS]:
        text = path.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"^[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                bad.append(f"{path.name}: {target} (no file)")
            elif anchor and dest.suffix == ".md":
                slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", dest.read_text(), re.M)}
                if anchor not in slugs:
                    bad.append(f"{path.name}: {target} (no heading)")
        for ref in re.findall(r"`?((?:docs|tests|dfav_fc|sim_bridge|ground_tools|docker)/"
                              r"[\w/.\-]+\.(?:md|py|yaml|json5|json|sh))\b(?:::(\w+))?",
                              text):
            file, name = ref
            dest = REPO / file
            if not dest.exists():
                bad.append(f"{path.name}: {file} (no file)")
            elif name and not re.search(rf"def {re.escape(name)}", dest.read_text()):
                bad.append(f"{path.name}: {file}::{name} (no such test)")
    assert not bad, "\n".join(bad)


def test_the_readme_figures_are_the_bench_file_and_nowhere_else():
    from ground_tools import bench_results

    bench = json.loads(bench_results.BENCH_JSON.read_text())
    assert bench_results.render(bench) in README.read_text(), \
        "regenerate with: python -m ground_tools.bench_results --render-only"
    for _, fig, _ in bench_results.ROWS:
        figure = fig(bench)
        for path in DOCS:
            assert figure not in path.read_text(), f"{figure!r} also in {path.name}"
