"""The one-command demo, short and headless, end to end (as `make demo` runs it)."""

import json
import os
import subprocess
import sys
from pathlib import Path


def _our_processes(marker: str) -> list[str]:
    """Command lines of live processes that mention ``marker`` (their --out folder)."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if marker in cmd:
            found.append(cmd)
    return found


def test_quick_demo_flies_tracks_records_and_leaves_nothing_running(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out_dir = tmp_path / "demo-out"
    res = subprocess.run([sys.executable, "-m", "ground_tools.cli", "demo", "--quick",
                          "--json", "--out", str(out_dir)],
                         capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr + "".join(
        p.read_text() for p in out_dir.glob("*.log"))
    summary = json.loads(res.stdout)
    (veh,) = summary["vehicles"]
    assert veh["samples"] >= 160          # the whole 8 s trajectory at 20 Hz (flight log)
    # Deterministic in lockstep (docs/architecture.md), measured with the default
    # controller (learned-dob): north 3.50, east 1.42, down 0.55 cm, 2 model updates
    # accepted and flown (versions 0..2; the first baseline after 8 s of flight). Honest
    # margins over those, not a limit that a lost learner would still pass.
    assert summary["controller"] == "learned-dob"
    mae = veh["mae_m"]
    assert mae["north"] < 0.045 and mae["east"] < 0.025 and mae["down"] < 0.015, mae
    assert veh["model_updates_accepted"] >= 1, veh
    assert len(veh["model_versions_flown"]) >= 2 and veh["model_versions_flown"][0] == 0, veh
    assert veh["compute_median_ms"] is not None
    # Nothing imported for the first time in flight, on the control thread: a lazy
    # scipy.signal import at the watchdog's first verdict (0.25 s after the first model
    # flew) once held realtime commands for 0.5-2.7 s, and flights were lost. Lockstep
    # hides the stall; the daemon's own stats (its last log line) name such modules.
    (stats_line,) = [ln for ln in (out_dir / "fc-dfav1.log").read_text().splitlines()
                     if ln.startswith("dfav-fc stats: ")]
    daemon = json.loads(stats_line.removeprefix("dfav-fc stats: "))
    assert daemon["model_gate"]["applied"] >= 1
    assert daemon["imported_in_flight"] == [], daemon["imported_in_flight"]
    rrd = Path(summary["recording"])
    assert rrd.exists() and rrd.stat().st_size > 10_000  # headless: recorded, not shown
    assert _our_processes(str(out_dir)) == []           # every process it started is gone
