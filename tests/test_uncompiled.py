"""Without a C compiler the MPC runs uncompiled (CasADi's virtual machine): ``dfav-fc run``
and the MPC bench say so once, loudly, with the cost measured at start.

The compiler is hidden the way a machine without one looks: no ``gcc``/``cc`` on ``PATH``,
``CC`` naming nothing, and an empty ``DFAV_CACHE_DIR`` (no compiled object to load).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

from ground_tools.launcher import free_udp_port

NOTICE = re.compile(r"MPC uncompiled: about \d+ ms per action \(no C compiler found")


def env_without_compiler(tmp_path) -> dict[str, str]:
    import os

    (tmp_path / "bin").mkdir()
    return {**os.environ, "PATH": str(tmp_path / "bin"), "CC": str(tmp_path / "no-such-cc"),
            "DFAV_CACHE_DIR": str(tmp_path / "cache")}


def test_the_daemon_says_once_that_the_mpc_runs_uncompiled(tmp_path):
    cmd = [sys.executable, "-m", "dfav_fc.cli", "run", "--no-bus",
           "--vehicle-bind", f"127.0.0.1:{free_udp_port()}",
           "--ground-bind", f"127.0.0.1:{free_udp_port()}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env_without_compiler(tmp_path))
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:           # ends at the ready line (or at exit)
            lines.append(line)
            if "dfav-fc run: ready" in line:
                break
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    out = "".join(lines) + rest
    assert len(NOTICE.findall(out)) == 1, out
    ready = next(ln for ln in lines if "dfav-fc run: ready" in ln)
    assert "MPC UNCOMPILED" in ready, ready
    assert proc.returncode == 0, out


def test_the_mpc_bench_says_so_too(tmp_path):
    res = subprocess.run([sys.executable, "-m", "dfav_fc.cli", "bench", "mpc", "--json",
                          "--no-reference", "--duration", "0.5"], capture_output=True,
                         text=True, timeout=300, env=env_without_compiler(tmp_path))
    assert res.returncode == 0, res.stderr
    assert len(NOTICE.findall(res.stderr)) == 1, res.stderr
    assert json.loads(res.stdout)["default"]["compiled"] is False
