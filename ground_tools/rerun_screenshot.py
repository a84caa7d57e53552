"""A recording's Rerun view as a PNG, without a display: the README's picture of a demo flight.

Why a command: the picture is evidence of what the demo shows (the wing fault, the
divergence, the model update, the error falling back), so it must come from a recording of
the build it describes, by a command anyone can run again, not from a hand-made screenshot.

It spawns the Rerun viewer headless (no window; the viewer draws offscreen through wgpu,
which needs a Vulkan adapter: on a machine without a GPU, Mesa's software one, Debian's
``mesa-vulkan-drivers``), opens the recording, waits until it has loaded, puts the time
cursor at the end of the flight (so every time-series panel shows the whole flight) and
saves the viewer's picture.

    python -m ground_tools.rerun_screenshot results/demo/demo.rrd docs/images/rerun_view.png
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

TIMELINE = "vehicle_time"     # dfav_fc.adapters.rerun_view logs on vehicle time


def _viewer_executable() -> str:
    """The viewer of this environment's rerun-sdk (its venv need not be on PATH)."""
    here = Path(sys.executable).with_name("rerun")
    found = str(here) if here.is_file() else shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("no 'rerun' viewer next to this Python or on PATH "
                                "(pip install rerun-sdk)")
    return found


def _wait_loaded(viewer, timeout_s: float):
    """The viewer's state once the recording has arrived whole, with its timeline."""
    deadline = time.monotonic() + timeout_s
    while True:
        st = viewer.get_state()
        rec = next((r for r in st.recordings if r.store_id == st.active_recording), None)
        tl = None if rec is None else next((t for t in rec.timelines if t.name == TIMELINE),
                                           None)
        if not st.loading and tl is not None and tl.end is not None:
            return tl
        if time.monotonic() > deadline:
            raise TimeoutError(f"the recording did not load within {timeout_s:g} s "
                               f"(still loading: {[s.name for s in st.loading]})")
        time.sleep(0.5)


# The viewer's side and time panels, collapsed: the picture is of the views.
_VIEWS_ONLY = {"/blueprint_panel": {"PanelBlueprint": {"state": "Collapsed"}},
               "/selection_panel": {"PanelBlueprint": {"state": "Collapsed"}},
               "/time_panel": {"TimePanelBlueprint": {"state": "Collapsed"}}}


def screenshot(rrd: Path, out: Path, size: str = "1600x900", settle_s: float = 8.0,
               timeout_s: float = 120.0) -> dict:
    """Render ``rrd`` to ``out`` (PNG); returns what was shown (timeline range, size)."""
    import rerun as rr

    from ground_tools.launcher import free_tcp_port

    if not rrd.is_file():
        raise FileNotFoundError(f"no recording at {rrd}")
    out.parent.mkdir(parents=True, exist_ok=True)
    viewer = rr.Viewer.spawn(headless=True, port=free_tcp_port(), hide_welcome_screen=True,
                             detach_process=False, executable_path=_viewer_executable(),
                             extra_args=["--window-size", size])
    try:
        try:
            viewer.open(str(rrd.resolve()))
        except (OSError, RuntimeError) as exc:
            raise RuntimeError(
                f"the headless Rerun viewer did not answer ({exc}); it draws through a "
                "Vulkan adapter, and without a GPU it needs Mesa's software one "
                "(Debian: apt-get install mesa-vulkan-drivers)") from exc
        tl = _wait_loaded(viewer, timeout_s)
        viewer.set_blueprint(_VIEWS_ONLY, "recording", mode="partial")
        viewer.set_time(TIMELINE, duration=tl.end * 1e-9, play_state="paused")
        # The views fetch and lay out their data after the cursor moves, and the start-up
        # notices fade: give both time before the picture.
        time.sleep(settle_s)
        viewer.save_screenshot(str(out.resolve()))
    finally:
        viewer.quit()
    if not out.is_file():
        raise RuntimeError(f"the viewer wrote no picture to {out}")
    return {"recording": str(rrd), "png": str(out), "timeline": TIMELINE,
            "start_s": tl.start * 1e-9, "end_s": tl.end * 1e-9, "size": size}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ground_tools.rerun_screenshot",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("rrd", type=Path, help="recording (.rrd), e.g. results/demo/demo.rrd")
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("--size", default="1600x900", help="viewer size in points (WxH)")
    p.add_argument("--settle", type=float, default=8.0,
                   help="seconds between moving the time cursor and the picture")
    a = p.parse_args(argv)
    try:
        info = screenshot(a.rrd, a.out, a.size, a.settle)
    except (OSError, RuntimeError, TimeoutError) as exc:
        print(f"rerun_screenshot: {exc}", file=sys.stderr)
        return 1
    print(f"{info['png']}: {info['recording']} at {info['end_s']:.2f} s of {TIMELINE} "
          f"({info['size']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
