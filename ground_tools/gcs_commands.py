"""``dfav-gcs status|arm|disarm|takeoff|goto|fly|land|params``: ground-station scripts over MAVLink.

Each command connects to the daemon's ground link (default ``udpout:127.0.0.1:14580``),
waits for its HEARTBEAT, does one job and exits: 0 on success, 3 when no vehicle answers,
4 when the vehicle refuses (the COMMAND_ACK result and the daemon's STATUSTEXT reason are
printed), 5 when a flight goal is not reached in time. Long operations show progress.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys
import time
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from dfav_fc.ground import MAV_CMD_DFAV_FLY_TRAJECTORY, TRAJECTORY_FORMS, TRAJECTORY_IDS  # noqa: E402
from ground_tools.client import GroundClient  # noqa: E402

EXIT_OK, EXIT_UNREACHABLE, EXIT_REFUSED, EXIT_TIMEOUT = 0, 3, 4, 5
KEEPALIVE_S = 0.02   # offboard setpoint stream: 50 Hz of wall time (see cmd_goto)
PX4_OFFBOARD = 6 << 16
PX4_HOLD = (4 << 16) | (3 << 24)
RESULTS = {v: k[len("MAV_RESULT_"):] for k, v in vars(mav).items()
           if k.startswith("MAV_RESULT_") and isinstance(v, int)}


# STATUSTEXTs of the daemon (dfav_fc/core/modes.py) that end a flight early.
LOST_TEXTS = ("state lost", "failsafe: ", "auto-disarm", "vehicle restarted", "disarmed")


class GcsError(Exception):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", default="udpout:127.0.0.1:14580",
                   help="MAVLink address of the daemon's ground link")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers")
    p.add_argument("--target-system", type=int, default=1)
    p.add_argument("--signing-key-file", default=None,
                   help="sign our messages (64 hex digits or a passphrase, as the daemon)")
    p.add_argument("--json", action="store_true", help="machine-readable output")


class Link:
    """One MAVLink connection to the daemon, as a ground station (sysid 255, compid 190):
    the commands' view of the one ground client (``ground_tools.client.GroundClient``)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        key = None
        if args.signing_key_file:
            from dfav_fc.adapters.mavlink_link import load_signing_key
            key = load_signing_key(args.signing_key_file)
        try:
            self.client = GroundClient.from_connection(
                args.connect, signing_key=key, target_system=args.target_system)
        except (ValueError, OSError) as exc:
            raise GcsError(EXIT_UNREACHABLE, str(exc)) from None
        self.mav = self.client.mav
        self._inbox: collections.deque = collections.deque()

    @property
    def texts(self) -> list[str]:
        """Every (reassembled) STATUSTEXT received so far."""
        return self.client.statustexts

    @property
    def last(self) -> dict:
        return self.client.last

    def close(self) -> None:
        self.client.close()

    def heartbeat(self) -> None:
        self.client.heartbeat()

    def recv(self, timeout: float):
        if not self._inbox:
            self._inbox.extend(self.client.poll(timeout))
        return self._inbox.popleft() if self._inbox else None

    def drain(self, seconds: float) -> None:
        """Take in whatever arrives for ``seconds`` (e.g. the chunks of a reason)."""
        self.wait_for("", seconds)

    def wait_for(self, kind: str, timeout: float, cond=lambda m: True,
                 keepalive: Callable[[], None] | None = None):
        """The next ``kind`` message meeting ``cond`` (None after ``timeout``). While it
        waits, ``keepalive`` (e.g. the offboard setpoint) is sent every KEEPALIVE_S."""
        end = time.monotonic() + timeout
        next_hb = next_keep = 0.0
        step = 0.2 if keepalive is None else KEEPALIVE_S
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_hb:
                self.heartbeat()
                next_hb = now + 1.0
            if keepalive is not None and now >= next_keep:
                keepalive()
                next_keep = now + KEEPALIVE_S
            m = self.recv(min(step, max(0.01, end - time.monotonic())))
            if m is not None and m.get_type() == kind and cond(m):
                return m
        return None

    def connect(self, timeout_s: float | None = None) -> None:
        """Wait for the vehicle's first HEARTBEAT (``--timeout`` unless ``timeout_s``)."""
        timeout_s = self.args.timeout if timeout_s is None else timeout_s
        hb = self.wait_for("HEARTBEAT", timeout_s,
                           lambda m: m.get_srcSystem() == self.args.target_system
                           and m.type != mav.MAV_TYPE_GCS)
        if hb is None:
            raise GcsError(EXIT_UNREACHABLE, f"no vehicle at {self.args.connect} (no HEARTBEAT "
                                             f"from system {self.args.target_system} within "
                                             f"{timeout_s:g} s)")

    def command(self, cmd: int, *params: float, frame: int | None = None,
                keepalive: Callable[[], None] | None = None) -> None:
        """COMMAND_LONG (or COMMAND_INT with a frame), then wait for its COMMAND_ACK
        (sending ``keepalive`` meanwhile, see :meth:`wait_for`)."""
        p = list(params) + [math.nan] * (7 - len(params))
        n_texts = len(self.texts)
        for attempt in range(3):
            if frame is None:
                self.mav.command_long_send(self.args.target_system, 1, cmd, attempt, *p)
            else:
                self.mav.command_int_send(self.args.target_system, 1, frame, cmd, 0, 0,
                                               *p[:4], int(p[4]), int(p[5]), p[6])
            ack = self.wait_for("COMMAND_ACK", self.args.timeout / 3, lambda m: m.command == cmd,
                                keepalive)
            if ack is not None:
                break
        else:
            raise GcsError(EXIT_UNREACHABLE, f"no COMMAND_ACK for command {cmd}")
        if ack.result != mav.MAV_RESULT_ACCEPTED:
            self.wait_for("STATUSTEXT", 0.3)
            why = "; ".join(self.texts[n_texts:]) or "no reason given"
            raise GcsError(EXIT_REFUSED, f"refused ({RESULTS.get(ack.result, ack.result)}): "
                                         f"{why}")

    def position(self, timeout: float = 2.0):
        return self.wait_for("LOCAL_POSITION_NED", timeout)


def flight_lost(link: Link, since: int, ignore: tuple[str, ...] = ()) -> str:
    """The daemon's STATUSTEXT (after ``since``) saying the flight is over, or ''.

    Every failsafe and every disarm is reported that way (``dfav_fc/core/modes.py``), so a
    lost vehicle ends the command at once instead of when its wait runs out. Texts holding
    one of ``ignore`` do not count (a normal landing's 'landed: disarmed')."""
    for t in link.texts[since:]:
        low = t.lower()
        if any(k in low for k in LOST_TEXTS) and not any(k in low for k in ignore):
            return t
    return ""


def _progress(text: str, json_out: bool) -> None:
    if not json_out:
        print(f"\r{text:<72s}", end="", file=sys.stderr, flush=True)


def cmd_status(link: Link, args: argparse.Namespace) -> dict:
    if args.watch:
        from ground_tools.gcs_watch import watch
        return watch(link, args)
    hb = link.last["HEARTBEAT"]
    pos = link.position()
    st = link.wait_for("SYS_STATUS", 2.0)
    out = {"system": hb.get_srcSystem(), "armed": bool(hb.base_mode
                                                       & mav.MAV_MODE_FLAG_SAFETY_ARMED),
           "custom_mode": int(hb.custom_mode), "system_status": int(hb.system_status)}
    if pos is not None:
        out["pos_ned_m"] = [pos.x, pos.y, pos.z]
        out["vel_ned_m_s"] = [pos.vx, pos.vy, pos.vz]
    if st is not None:
        out["sensors_healthy"] = int(st.onboard_control_sensors_health)
    return out


def cmd_arm(link: Link, args: argparse.Namespace, arm: bool = True) -> dict:
    if arm and link.position(args.timeout) is None:
        # The daemon reports a position only once it has a vehicle state to arm with.
        raise GcsError(EXIT_REFUSED, "the vehicle reports no position yet (no vehicle state)")
    link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)
    return {"armed": arm}


def cmd_takeoff(link: Link, args: argparse.Namespace) -> dict:
    alt = math.nan if args.alt is None else args.alt
    link.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt,
                 frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    out = {"takeoff": True, "alt_m": None if math.isnan(alt) else alt}
    if args.wait > 0 and not math.isnan(alt):
        end = time.monotonic() + args.wait
        n_texts = len(link.texts)
        while time.monotonic() < end:
            lost = flight_lost(link, n_texts)
            if lost:
                raise GcsError(EXIT_REFUSED, f"takeoff: vehicle lost: {lost}")
            pos = link.wait_for("LOCAL_POSITION_NED", 0.5)
            if pos is not None:
                _progress(f"takeoff: altitude {-pos.z:5.2f} / {alt:g} m", args.json)
                if abs(-pos.z - alt) <= args.tolerance and abs(pos.vz) < 0.2:
                    if not args.json:
                        print(file=sys.stderr)
                    return {**out, "reached_alt_m": -pos.z}
        raise GcsError(EXIT_TIMEOUT, f"altitude {alt:g} m not reached within {args.wait:g} s")
    return out


def cmd_goto(link: Link, args: argparse.Namespace) -> dict:
    """Offboard position setpoints at 50 Hz until within --tolerance, then HOLD there."""
    target = (args.north, args.east, args.down)
    # Ignore velocity (bits 3-5), acceleration (6-8) and yaw rate (11): a position (+ yaw)
    # setpoint. Bit 9 would mean "force", which the daemon rightly refuses.
    mask = 0b1001_1111_1000
    yaw = math.radians(args.yaw_deg) if args.yaw_deg is not None else 0.0
    if args.yaw_deg is None:
        mask |= 1 << 10

    def send() -> None:
        link.mav.set_position_target_local_ned_send(
            0, args.target_system, 1, mav.MAV_FRAME_LOCAL_NED, mask, *target, 0, 0, 0,
            0, 0, 0, yaw, 0)

    # The stream runs every KEEPALIVE_S of wall time for the whole command, through the
    # mode switch's wait for its ACK too. The daemon's offboard timeout counts control time,
    # and in lockstep that runs several times faster than the wall: at 10x, a setpoint every
    # 0.1 s of wall time is one per second of flight, the timeout (docs/interfaces.md,
    # Failsafes). Offboard needs a live stream before the switch.
    link.wait_for("", 5 * KEEPALIVE_S, keepalive=send)
    n_texts = len(link.texts)           # what the daemon says from the switch on
    link.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0,
                 keepalive=send)
    end = time.monotonic() + args.wait
    dist = math.inf
    while time.monotonic() < end:
        # The daemon left OFFBOARD (its setpoint-loss failsafe) or lost the flight: say so
        # now, with its words, instead of waiting out --wait for a vehicle that holds.
        left = [t for t in link.texts[n_texts:] if "offboard setpoints lost" in t.lower()]
        lost = left[0] if left else flight_lost(link, n_texts)
        if lost:
            if not args.json:
                print(file=sys.stderr)
            raise GcsError(EXIT_REFUSED, f"goto {target}: {lost}")
        pos = link.wait_for("LOCAL_POSITION_NED", 0.1, keepalive=send)
        if pos is not None:
            dist = math.dist((pos.x, pos.y, pos.z), target)
            _progress(f"goto {target}: {dist:6.2f} m to go", args.json)
            if dist <= args.tolerance:
                break
    if not args.json:
        print(file=sys.stderr)
    link.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    if dist > args.tolerance:
        raise GcsError(EXIT_TIMEOUT, f"did not reach {target} within {args.wait:g} s "
                                     f"({dist:.2f} m away)")
    return {"reached": list(target), "distance_m": dist}


def cmd_fly(link: Link, args: argparse.Namespace) -> dict:
    ids = {v: k for k, v in TRAJECTORY_IDS.items()}
    forms = {v: k for k, v in TRAJECTORY_FORMS.items()}
    then_land = bool(getattr(args, "land", False))
    link.command(MAV_CMD_DFAV_FLY_TRAJECTORY, ids[args.trajectory], forms[args.form],
                 args.duration, 0.0, 1.0 if then_land else 0.0)
    start = time.monotonic()
    n_texts = len(link.texts)
    # Vehicle time may run slower than the wall clock (a loaded machine, lockstep), so the
    # default wait is generous; the daemon reports progress in STATUSTEXT as it goes.
    wait = args.wait if args.wait > 0 else 10 * args.duration + 60
    next_hb = 0.0
    while time.monotonic() - start < wait:
        if time.monotonic() >= next_hb:  # stay a live peer: the daemon drops silent ones
            link.heartbeat()
            next_hb = time.monotonic() + 1.0
        link.recv(0.2)
        lost = flight_lost(link, n_texts)
        if lost:
            raise GcsError(EXIT_REFUSED, f"{args.trajectory}: vehicle lost: {lost}")
        done = [t for t in link.texts[n_texts:] if "finished" in t.lower()]
        pct = [t for t in link.texts[n_texts:] if "%" in t]
        _progress(f"flying {args.trajectory} ({args.form}, {args.duration:g} s): "
                  f"{pct[-1] if pct else 'started'}", args.json)
        if done:
            if not args.json:
                print(file=sys.stderr)
            return {"trajectory": args.trajectory, "form": args.form, "status": done[-1]}
    raise GcsError(EXIT_TIMEOUT, f"{args.trajectory} did not report 'finished' within "
                                 f"{wait:g} s")


def cmd_land(link: Link, args: argparse.Namespace) -> dict:
    link.command(mav.MAV_CMD_NAV_LAND)
    if args.wait <= 0:
        return {"landing": True}
    return wait_landed(link, args)


def wait_disarmed(link: Link, timeout_s: float) -> bool:
    """Until the autopilot's HEARTBEAT says disarmed (a landed vehicle disarms itself after
    COM_DISARM_LAND), ``timeout_s`` wall seconds at most; True if it did."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        hb = link.wait_for("HEARTBEAT", 0.5, lambda m: m.get_srcComponent() == 1)
        if hb is not None and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            return True
    return False


def wait_landed(link: Link, args: argparse.Namespace) -> dict:
    """Until the vehicle reports itself on the ground (EXTENDED_SYS_STATE), ``args.wait``
    wall seconds at most; heartbeats go out meanwhile (``wait_for``)."""
    end = time.monotonic() + args.wait
    while time.monotonic() < end:
        ext = link.wait_for("EXTENDED_SYS_STATE", 0.5)
        if ext is not None and ext.landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
            return {"landed": True}
        pos = link.last.get("LOCAL_POSITION_NED")
        if pos is not None:
            _progress(f"landing: z = {pos.z:6.2f} m", args.json)
    raise GcsError(EXIT_TIMEOUT, f"not on the ground after {args.wait:g} s")


def add_arguments_status(p):
    from dfav_fc.adapters.zenoh_bus import add_bus_arguments
    add_common(p)
    p.add_argument("--watch", action="store_true",
                   help="live view at 2 Hz (mode, armed, position, speed, health, controller "
                        "mode and model version from the Zenoh bus) until Ctrl-C")
    p.add_argument("--count", type=int, default=0, help="with --watch: stop after N frames")
    p.add_argument("--vehicle-id", default="dfav1", help="with --watch: the bus's vehicle id")
    p.add_argument("--no-bus", action="store_true", help="with --watch: MAVLink only")
    add_bus_arguments(p)


def param_units() -> dict[str, tuple[str, str]]:
    """name -> (unit, meaning), read from the daemon's parameter table as it is (its
    defaults; units and meanings do not depend on the configuration). MAVLink carries no
    units."""
    import types

    from dfav_fc.daemon import Daemon, DaemonConfig
    defs = Daemon._param_defs(types.SimpleNamespace(config=DaemonConfig()))  # type: ignore
    return {d.name: (d.unit, d.doc + (" (read-only)" if d.read_only else "")) for d in defs}


def _param_row(m, units: dict[str, tuple[str, str]]) -> dict:
    unit, doc = units.get(m.param_id, ("", ""))
    return {"name": m.param_id, "value": float(m.param_value), "unit": unit, "meaning": doc}


def _print_params(rows: list[dict], json_out: bool) -> None:
    if json_out:
        return
    for r in rows:
        print(f"{r['name']:<17s} {r['value']:>12g} {r['unit']:<8s} {r['meaning']}")


def cmd_params(link: Link, args: argparse.Namespace) -> dict:
    units = param_units()
    ts = args.target_system
    if args.action == "list":
        got: dict[int, object] = {}
        count = 0
        for _attempt in range(3):
            if not got:
                link.mav.param_request_list_send(ts, 1)
            else:                       # what was lost, by index
                for i in [i for i in range(count) if i not in got][:20]:
                    link.mav.param_request_read_send(ts, 1, b"", i)
            while True:
                m = link.wait_for("PARAM_VALUE", args.timeout)
                if m is None:
                    break
                count = m.param_count
                got[m.param_index] = m
                if len(got) >= count:
                    break
            if count and len(got) >= count:
                break
        if not count or len(got) < count:
            raise GcsError(EXIT_UNREACHABLE, f"got {len(got)} of {count} parameters")
        rows = [_param_row(got[i], units) for i in sorted(got)]
        _print_params(rows, args.json)
        return {"count": count, "params": rows} if args.json else {"count": count}
    name = args.name
    if name is None:
        raise GcsError(EXIT_REFUSED, f"params {args.action} needs a NAME")
    if args.action == "get":
        for _attempt in range(3):
            link.mav.param_request_read_send(ts, 1, name.encode("ascii"), -1)
            m = link.wait_for("PARAM_VALUE", args.timeout / 3, lambda m: m.param_id == name)
            if m is not None:
                row = _param_row(m, units)
                _print_params([row], args.json)
                return row if args.json else {"name": name, "value": row["value"]}
        raise GcsError(EXIT_REFUSED, f"no parameter {name} (no PARAM_VALUE; "
                                     f"{'; '.join(link.texts) or 'no reason given'})")
    if args.value is None:
        raise GcsError(EXIT_REFUSED, "params set needs NAME VALUE")
    n_texts = len(link.texts)
    for _attempt in range(3):
        link.mav.param_set_send(ts, 1, name.encode("ascii"), args.value,
                                     mav.MAV_PARAM_TYPE_REAL32)
        m = link.wait_for("PARAM_VALUE", args.timeout / 3, lambda m: m.param_id == name)
        if m is not None:
            break
    else:
        link.drain(0.3)
        why = "; ".join(link.texts[n_texts:]) or "no PARAM_VALUE"
        raise GcsError(EXIT_REFUSED, f"set {name} refused: {why}")
    if not math.isclose(m.param_value, args.value, rel_tol=1e-6, abs_tol=1e-6):
        link.drain(0.3)
        why = "; ".join(t for t in link.texts[n_texts:] if "PARAM_SET" in t) or \
            "value unchanged"
        raise GcsError(EXIT_REFUSED, f"set {name} refused: {why} (still {m.param_value:g})")
    row = _param_row(m, units)
    _print_params([row], args.json)
    return row if args.json else {"name": name, "value": row["value"]}


def add_arguments_params(p):
    add_common(p)
    p.add_argument("action", choices=("list", "get", "set"))
    p.add_argument("name", nargs="?", default=None, help="parameter name (get, set)")
    p.add_argument("value", nargs="?", type=float, default=None, help="new value (set)")


def add_arguments_arm(p):
    add_common(p)


add_arguments_disarm = add_arguments_arm


def add_arguments_takeoff(p):
    add_common(p)
    p.add_argument("--alt", type=float, default=None, help="altitude above home, m")
    p.add_argument("--wait", type=float, default=0.0, help="wait until at --alt, s (0: no)")
    p.add_argument("--tolerance", type=float, default=0.3, help="altitude tolerance, m")


def add_arguments_goto(p):
    add_common(p)
    for axis in ("north", "east", "down"):
        p.add_argument(axis, type=float, help=f"{axis} position (local NED), m")
    p.add_argument("--yaw-deg", type=float, default=None)
    p.add_argument("--tolerance", type=float, default=0.2, help="arrival radius, m")
    p.add_argument("--wait", type=float, default=30.0, help="give up after, s")


def add_arguments_fly(p):
    add_common(p)
    p.add_argument("trajectory", choices=sorted(TRAJECTORY_IDS.values()))
    p.add_argument("--form", choices=sorted(TRAJECTORY_FORMS.values()), default="feasible")
    p.add_argument("--duration", type=float, default=20.0, help="seconds")
    p.add_argument("--wait", type=float, default=0.0,
                   help="give up after this many wall seconds (0: 10 x duration + 60)")
    p.add_argument("--land", action="store_true",
                   help="land where the trajectory ends, at a defined vehicle time (the "
                        "command's param5), instead of holding there")


def add_arguments_land(p):
    add_common(p)
    p.add_argument("--wait", type=float, default=0.0, help="wait until landed, s (0: no)")


HANDLERS = {"status": cmd_status, "arm": cmd_arm,
            "disarm": lambda link, a: cmd_arm(link, a, arm=False), "takeoff": cmd_takeoff,
            "goto": cmd_goto, "fly": cmd_fly, "land": cmd_land, "params": cmd_params}


def main(args: argparse.Namespace) -> int:
    link = None
    try:
        link = Link(args)
        link.connect()
        result = HANDLERS[args.cmd](link, args)
    except GcsError as exc:
        print(f"dfav-gcs {args.cmd}: {exc}", file=sys.stderr)
        return exc.code
    except OSError as exc:
        print(f"dfav-gcs {args.cmd}: cannot open {args.connect}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    finally:
        if link is not None:
            link.close()
    if args.json:
        print(json.dumps(result))
    else:
        print(" ".join(f"{k}={v}" for k, v in result.items()))
    return EXIT_OK
