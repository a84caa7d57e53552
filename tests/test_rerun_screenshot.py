"""``ground_tools.rerun_screenshot``: a recorded lockstep flight drawn by the headless Rerun
viewer (a real viewer process, drawing through Mesa's software Vulkan adapter), against the
same layout with no flight in it."""

from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from PIL import Image

from dfav_fc.adapters.rerun_view import RerunSink, open_recording
from dfav_fc.core.params import VehicleParams
from dfav_fc.core.reference import make_trajectory
from dfav_fc.core.setpoints import TrajectoryReference
from dfav_fc.telemetry import step_messages
from ground_tools import rerun_screenshot
from sim_bridge.lockstep import make_loop, run_lockstep
from sim_bridge.scenario import plant_config

VULKAN_ICDS = [p for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")
               for p in Path(d).glob("*.json")]

pytestmark = pytest.mark.skipif(
    not VULKAN_ICDS, reason="the headless Rerun viewer needs a Vulkan adapter "
                            "(apt-get install mesa-vulkan-drivers)")


def _record(path: Path, duration_s: float) -> None:
    """A helix flight of ``duration_s`` through RerunSink, as the demo records one."""
    rec, _ = open_recording("dfav_fleet", save=path, spawn=False)
    sink = RerunSink(rec)
    params = VehicleParams()
    ref = TrajectoryReference(make_trajectory("helix", "feasible", 30.0), params,
                              offset_ned_m=(0.0, 0.0, -50.0))

    def hook(meas, out):
        for _, msg in step_messages("shot1", out.t_s, meas.x, out, model_version=0):
            sink.log(msg)

    run_lockstep(make_loop("cfc", ref, params), plant_config(1, seed=0), duration_s,
                 step_hook=hook)
    sink.close()
    rr.disconnect()


def _drawn(png: Path) -> int:
    """Coloured pixels (the series' lines; the viewer's own chrome is grey) of the
    time-series views, the right three fifths of the layout."""
    a = np.asarray(Image.open(png).convert("RGB"), dtype=int)
    right = a[:, a.shape[1] * 2 // 5:]
    return int(np.count_nonzero(right.max(axis=2) - right.min(axis=2) > 80))


def test_screenshot_draws_the_whole_recorded_flight(tmp_path):
    """Against one step of the same flight (the same views, one point each)."""
    shots = {}
    for name, duration_s in (("flight", 4.0), ("one_step", 0.05)):
        rrd, png = tmp_path / f"{name}.rrd", tmp_path / f"{name}.png"
        _record(rrd, duration_s)
        info = rerun_screenshot.screenshot(rrd, png, size="1200x700", settle_s=3.0)
        assert Image.open(png).size == (1200, 700)
        shots[name] = (info, _drawn(png))
    info, drawn = shots["flight"]
    # The cursor went to the flight's end: every plotted series is shown whole.
    assert info["end_s"] - info["start_s"] == pytest.approx(4.0 - 0.05, abs=0.06)
    assert drawn > 2 * shots["one_step"][1]


def test_screenshot_refuses_a_missing_recording(tmp_path, capsys):
    assert rerun_screenshot.main([str(tmp_path / "none.rrd"), str(tmp_path / "x.png")]) == 1
    assert "no recording at" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
