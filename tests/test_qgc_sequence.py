"""QGroundControl's connection sequence, replayed by a pymavlink client against the real daemon
(lockstep vehicle behind it), in QGC's order with QGC's time-outs and retries.

Source (QGroundControl master, src/Vehicle/InitialConnectStateMachine.{h,cc}; the time-outs
from Vehicle.h, ParameterManager.{h,cc}, PlanManager.h; docs/interfaces.md has the table):
HEARTBEAT; REQUEST_MESSAGE AUTOPILOT_VERSION; REQUEST_MESSAGE PROTOCOL_VERSION (not for
ArduPilot); REQUEST_MESSAGE AVAILABLE_MODES (standard modes, index 1); REQUEST_MESSAGE
COMPONENT_METADATA, then COMPONENT_INFORMATION; the parameters (MAVLink FTP only for ArduPilot,
so PARAM_REQUEST_LIST for a PX4 autopilot); the mission, fence and rally downloads.

A command is QGC's ``sendMavCommand``: up to 3 tries, 3 s each for the COMMAND_ACK. The test
fails if a request goes unanswered within that budget; what QGC does with the answer (an
UNSUPPORTED is an answer: QGC moves on) is asserted where it matters.
"""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as m2

from dfav_fc.adapters.mavlink_extra import MAVLINK_MSG_ID_PROTOCOL_VERSION
from ground_tools.client import GroundClient
from ground_tools.launcher import Stack

CMD_TRIES, CMD_ACK_TIMEOUT_S = 3, 3.0                   # Vehicle.h
PARAM_LIST_TRIES, PARAM_INITIAL_TIMEOUT_S = 1 + 4, 5.0  # ParameterManager: 4 list retries
PARAM_WAIT_TIMEOUT_S, PARAM_READ_TRIES = 3.0, 5         # then per missing index
MISSION_TRIES, MISSION_ACK_TIMEOUT_S = 1 + 5, 1.5       # PlanManager.h
MSG_ID_AVAILABLE_MODES, MSG_ID_COMPONENT_METADATA, MSG_ID_COMPONENT_INFORMATION = 435, 397, 395


class QgcReplay:
    """QGC's side of the link: its heartbeat at 1 Hz, commands with QGC's retries."""

    def __init__(self, client: GroundClient) -> None:
        self.c = client
        self.log: list[str] = []
        self._reads = 0

    def _wait(self, timeout_s: float, pred):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.c.heartbeat()
            for m in self.c.poll(0.05):
                if pred(m):
                    return m
        return None

    def heartbeat(self) -> m2.MAVLink_heartbeat_message | None:
        return self._wait(CMD_TRIES * CMD_ACK_TIMEOUT_S, lambda m: m.get_type() == "HEARTBEAT"
                          and m.get_srcComponent() == 1)

    def request_message(self, msg_id: int, param2: float = 0.0):
        """(MAV_RESULT, the message or None); None result: never acked within the budget."""
        for attempt in range(CMD_TRIES):
            self.c.send(self.c.mav.command_long_encode(1, 1, m2.MAV_CMD_REQUEST_MESSAGE, attempt,
                                                       msg_id, param2, 0, 0, 0, 0, 0))
            got: dict = {}

            def pred(m, got=got):
                if m.get_type() == "COMMAND_ACK" and m.command == m2.MAV_CMD_REQUEST_MESSAGE:
                    got["ack"] = m.result
                elif m.get_msgId() == msg_id:
                    got["msg"] = m
                return "ack" in got and ("msg" in got or got["ack"] != 0)

            self._wait(CMD_ACK_TIMEOUT_S, pred)
            if "ack" in got:
                self.log.append(f"REQUEST_MESSAGE {msg_id}: result {got['ack']}")
                return got["ack"], got.get("msg")
        self.log.append(f"REQUEST_MESSAGE {msg_id}: no answer")
        return None, None

    def parameters(self) -> tuple[int, dict[int, str]]:
        seen: dict[int, str] = {}
        count = [0]

        def take(m) -> bool:
            if m.get_type() == "PARAM_VALUE":
                count[0] = m.param_count
                seen[m.param_index] = m.param_id
            return False

        for _ in range(PARAM_LIST_TRIES):
            self.c.send(self.c.mav.param_request_list_encode(1, 0))   # MAV_COMP_ID_ALL
            first = self._wait(PARAM_INITIAL_TIMEOUT_S, lambda m: m.get_type() == "PARAM_VALUE")
            if first is not None:
                take(first)
                break
        else:
            return 0, seen
        # the rest stream in; QGC's wait timer restarts on every PARAM_VALUE
        while self._wait(PARAM_WAIT_TIMEOUT_S, lambda m: take(m) or
                         (count[0] and len(seen) >= count[0])) is None:
            missing = [i for i in range(count[0]) if i not in seen]
            if not missing:
                break
            self._reads += 1
            if self._reads > PARAM_READ_TRIES:
                break
            for i in missing[:10]:                                    # QGC's batch of 10
                self.c.send(self.c.mav.param_request_read_encode(1, 1, b"", i))
        self.log.append(f"parameters: {len(seen)} of {count[0]}")
        return count[0], seen

    def mission_count(self, mission_type: int) -> int | None:
        for _ in range(MISSION_TRIES):
            self.c.send(self.c.mav.mission_request_list_encode(1, 1, mission_type))
            m = self._wait(MISSION_ACK_TIMEOUT_S, lambda m: m.get_type() == "MISSION_COUNT"
                           and m.mission_type == mission_type)
            if m is not None:
                self.log.append(f"mission type {mission_type}: count {m.count}")
                return int(m.count)
        self.log.append(f"mission type {mission_type}: no answer")
        return None


def test_qgroundcontrol_connection_sequence_is_answered_within_qgc_budget():
    stack = Stack().start()
    client = GroundClient(stack.ground_addr)
    q = QgcReplay(client)
    try:
        hb = q.heartbeat()
        assert hb is not None and hb.autopilot == m2.MAV_AUTOPILOT_PX4
        res, av = q.request_message(m2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert res == m2.MAV_RESULT_ACCEPTED and av is not None, q.log
        caps = av.capabilities
        assert caps & m2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        res, pv = q.request_message(MAVLINK_MSG_ID_PROTOCOL_VERSION)
        assert res == m2.MAV_RESULT_ACCEPTED and pv.max_version == 200, q.log
        for msg_id, param2 in ((MSG_ID_AVAILABLE_MODES, 1), (MSG_ID_COMPONENT_METADATA, 0),
                               (MSG_ID_COMPONENT_INFORMATION, 0)):
            res, _ = q.request_message(msg_id, param2)
            assert res is not None, q.log                 # answered (UNSUPPORTED: QGC moves on)
        count, seen = q.parameters()
        assert count == 26 and sorted(seen) == list(range(count)), q.log
        assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "GF_MAX_HOR_DIST"} <= set(seen.values())
        assert q.mission_count(m2.MAV_MISSION_TYPE_MISSION) == 0, q.log
        # QGC downloads fence and rally points if AUTOPILOT_VERSION advertises them (and, when
        # it gets no AUTOPILOT_VERSION, assumes them for PX4): answered either way
        assert q.mission_count(m2.MAV_MISSION_TYPE_FENCE) == 0, q.log
        assert q.mission_count(m2.MAV_MISSION_TYPE_RALLY) == 0, q.log
    finally:
        client.close()
        daemon, vehicle = stack.stop()
    g = daemon["ground"]
    assert g["counters"].get("handler_errors", 0) == 0
    assert daemon["actuator_bounds_violations"] == 0
