"""``dfav-gcs status --watch``: a live terminal view of the vehicle, refreshed at 2 Hz.

MAVLink gives mode, armed state, position, speed and the SYS_STATUS health bits; the
controller's mode (lqr / mpc / fallback) and model version exist only on the Zenoh bus
(``dfav/<id>/diagnostics``), so the view subscribes there too and says "no bus" without it.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from typing import Any

from pymavlink.dialects.v20 import common as mav

from dfav_fc.ground import MODE_TO_PX4, px4_custom_mode

REFRESH_S = 0.5
MODE_NAMES = {px4_custom_mode(*v): k.name for k, v in MODE_TO_PX4.items() if k.name != "FAILSAFE"}
HEALTH_BITS = (("gyro", mav.MAV_SYS_STATUS_SENSOR_3D_GYRO),
               ("accel", mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
               ("mag", mav.MAV_SYS_STATUS_SENSOR_3D_MAG),
               ("baro", mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE),
               ("position", mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION),
               ("geofence", mav.MAV_SYS_STATUS_GEOFENCE),
               ("motors", mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS))
STATES = {v: k[len("MAV_STATE_"):] for k, v in vars(mav).items()
          if k.startswith("MAV_STATE_") and isinstance(v, int)}


def snapshot(last: dict[str, Any], diag: Any | None, bus_note: str) -> dict[str, Any]:
    """What the view shows, from the newest messages (also the --json line)."""
    out: dict[str, Any] = {}
    hb = last.get("HEARTBEAT")
    if hb is not None:
        name = MODE_NAMES.get(int(hb.custom_mode), f"custom {int(hb.custom_mode)}")
        if hb.system_status == mav.MAV_STATE_EMERGENCY:
            name = "FAILSAFE"
        out["mode"] = name
        out["armed"] = bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        out["system_status"] = STATES.get(int(hb.system_status), str(hb.system_status))
    pos = last.get("LOCAL_POSITION_NED")
    if pos is not None:
        out["pos_ned_m"] = [round(pos.x, 2), round(pos.y, 2), round(pos.z, 2)]
        out["speed_m_s"] = round(math.sqrt(pos.vx ** 2 + pos.vy ** 2 + pos.vz ** 2), 2)
    st = last.get("SYS_STATUS")
    if st is not None:
        out["health"] = {n: ("ok" if st.onboard_control_sensors_health & b else
                             "FAIL" if st.onboard_control_sensors_enabled & b else "off")
                         for n, b in HEALTH_BITS if st.onboard_control_sensors_present & b}
    if diag is not None:
        out["controller_mode"] = diag.mode
        out["model_version"] = diag.model_version
    else:
        out["controller_mode"] = out["model_version"] = bus_note
    return out


def render(snap: dict[str, Any]) -> Any:
    from rich.table import Table

    t = Table(title="dfav", show_header=False, expand=False)
    t.add_column("what", style="bold")
    t.add_column("value")
    armed = snap.get("armed")
    t.add_row("mode", str(snap.get("mode", "-")))
    t.add_row("armed", "-" if armed is None else ("[red]ARMED[/red]" if armed else "disarmed"))
    t.add_row("status", str(snap.get("system_status", "-")))
    p = snap.get("pos_ned_m")
    t.add_row("position NED (m)", "-" if p is None else f"{p[0]:7.2f} {p[1]:7.2f} {p[2]:7.2f}")
    t.add_row("speed (m/s)", str(snap.get("speed_m_s", "-")))
    health = snap.get("health", {})
    t.add_row("health", " ".join(f"{n}:{'[green]ok[/green]' if v == 'ok' else f'[red]{v}[/red]'}"
                                 for n, v in health.items()) or "-")
    t.add_row("controller", str(snap.get("controller_mode")))
    t.add_row("model version", str(snap.get("model_version")))
    return t


def _open_bus(args: Any, on_diag) -> tuple[Any | None, str]:
    if getattr(args, "no_bus", False):
        return None, "no bus (--no-bus)"
    try:
        from dfav_fc.adapters.zenoh_bus import Bus, bus_config_from_args
        bus = Bus(bus_config_from_args(args), "gcs")
        bus.subscribe("diagnostics", on_diag, args.vehicle_id)
        return bus, "no control step yet"      # the daemon publishes it while it controls
    except Exception as exc:   # the bus is optional here: the MAVLink part still works
        return None, f"no bus ({type(exc).__name__})"


def watch(link: Any, args: Any) -> dict[str, Any]:
    """Refresh at 2 Hz until Ctrl-C (SIGINT) or ``--count`` frames; the last snapshot.

    SIGINT is made to raise KeyboardInterrupt here even when the process inherited it
    ignored (a background job of a non-interactive shell), as the other tools do."""
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return _watch(link, args)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _watch(link: Any, args: Any) -> dict[str, Any]:
    # The newest diagnostics, replaced whole by Zenoh's thread (one reference assignment,
    # atomic): no lock, so a Ctrl-C can never leave one held that the callback waits for
    # while the session's close waits for the callback.
    diag: list[Any] = [None]

    def on_diag(msg: Any) -> None:
        diag[0] = msg

    bus, note = _open_bus(args, on_diag)
    snap: dict[str, Any] = {}
    frames = 0
    try:
        live = None
        if not args.json:
            from rich.live import Live
            live = Live(render(snap), refresh_per_second=4, transient=False)
            live.start()
        try:
            while args.count <= 0 or frames < args.count:
                t_end = time.monotonic() + REFRESH_S
                link.heartbeat()
                while time.monotonic() < t_end:
                    link.recv(max(0.01, t_end - time.monotonic()))
                snap = snapshot(link.last, diag[0], note)
                frames += 1
                if live is not None:
                    live.update(render(snap))
                else:
                    import json
                    print(json.dumps(snap), flush=True)
        except KeyboardInterrupt:
            pass
        finally:
            if live is not None:
                live.stop()
    finally:
        if bus is not None:     # bounded: a session close that hangs must not keep Ctrl-C
            closer = threading.Thread(target=bus.close, name="bus-close", daemon=True)
            closer.start()
            closer.join(5.0)
    return {**snap, "frames": frames}
