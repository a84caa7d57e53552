"""MAVLink messages that ground stations use but pymavlink's common dialect lacks.

PROTOCOL_VERSION (id 300, minimal.xml): QGroundControl asks every non-ArduPilot vehicle for it
at connect (REQUEST_MESSAGE 300) and, without an answer, assumes MAVLink 1, which disables its
fence and rally downloads. pymavlink 2.4 does not generate it, so it is defined here the way
mavgen writes messages (the CRC extra, 217, is mavgen's over the field list; a test recomputes
it) and registered so that our links decode it too.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

from dfav_fc.adapters.mavlink_link import mavlink2

MAVLINK_MSG_ID_PROTOCOL_VERSION = 300


class MAVLink_protocol_version_message(mavlink2.MAVLink_message):
    """Version and capability of the protocol version in use."""

    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash",
                  "library_version_hash"]
    ordered_fieldnames = list(fieldnames)
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int,
                 spec_version_hash: Sequence[int], library_version_hash: Sequence[int]) -> None:
        mavlink2.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav: mavlink2.MAVLink, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.version, self.min_version, self.max_version, *self.spec_version_hash[:8],
            *self.library_version_hash[:8]), force_mavlink1=force_mavlink1)


setattr(MAVLink_protocol_version_message, "name",  # noqa: B010 (as mavgen does)
        mavlink2.mavlink_msg_deprecated_name_property())
mavlink2.mavlink_map.setdefault(MAVLINK_MSG_ID_PROTOCOL_VERSION, MAVLink_protocol_version_message)


def protocol_version(version: int = 200, min_version: int = 100, max_version: int = 200
                     ) -> MAVLink_protocol_version_message:
    """MAVLink 2 in use, MAVLink 1 understood; no spec/library hashes (all zero)."""
    return MAVLink_protocol_version_message(version, min_version, max_version, [0] * 8, [0] * 8)
