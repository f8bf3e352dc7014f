"""RTDE (UR Real-Time Data Exchange, protocol version 2) framing and recipes: bytes in, values out.

Every message is `uint16 size` (header included, big-endian) + `uint8 type` + payload. The types
the UR controller twin speaks (facts from the RTDE guide and ur_rtde 1.6.5's rtde.cpp):

    V  request protocol version   client: uint16 version            server: uint8 accepted
    v  get controller version     client: (empty)                   server: uint32 major, minor, bugfix, build
    O  setup output recipe        client: double frequency + names  server: uint8 recipe id + types
    I  setup input recipe         client: names                     server: uint8 recipe id + types
    S  start / P pause            client: (empty)                   server: uint8 accepted
    U  data package               uint8 recipe id + the recipe's values, in order
    M  text message               server: uint8 len + text + uint8 len + source + uint8 warning level

Recipe names are comma separated; the answer lists the type of each (`DOUBLE`, `VECTOR6D`, ...),
`NOT_FOUND` for an unknown name and `IN_USE` for an input another client already writes.
Pure: no sockets, no clocks.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass

HEADER = struct.Struct(">HB")
PROTOCOL_VERSION = 2

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

# Wire format of each RTDE type (big-endian).
TYPE_FORMAT = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
VECTOR_LEN = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}


def _registers(prefix: str, typ: str, n: int = 48) -> dict[str, str]:
    return {f"{prefix}{i}": typ for i in range(n)}


# Controller outputs the twin can report (the RTDE guide's names and types, e-Series 5.11).
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D",
    "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "actual_qdd": "VECTOR6D",
    "actual_current": "VECTOR6D",
    "actual_current_window": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D",
    "script_control_line": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
    **_registers("output_int_register_", "INT32"),
    **_registers("output_double_register_", "DOUBLE"),
    **{f"output_bit_register_{i}": "BOOL" for i in range(64, 128)},
    # inputs can be read back as outputs too
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    **_registers("input_int_register_", "INT32"),
    **_registers("input_double_register_", "DOUBLE"),
}

# Controller inputs a client may write.
INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
    **_registers("input_int_register_", "INT32"),
    **_registers("input_double_register_", "DOUBLE"),
    "external_force_torque": "VECTOR6D",
}


def pack_message(msg_type: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), msg_type) + payload


class MessageReader:
    """Splits a byte stream into (type, payload) messages. A size below the header is unrecoverable
    (the stream has lost its framing): `broken` is set and nothing more is returned."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.broken = False

    def feed(self, data: bytes) -> Iterator[tuple[int, bytes]]:
        self._buf += data
        while not self.broken and len(self._buf) >= HEADER.size:
            size, msg_type = HEADER.unpack_from(self._buf)
            if size < HEADER.size:
                self.broken = True
                return
            if len(self._buf) < size:
                return
            payload = bytes(self._buf[HEADER.size : size])
            del self._buf[:size]
            yield msg_type, payload


@dataclass
class Recipe:
    """One set-up recipe: names, their types and the struct that packs a data package of them."""

    recipe_id: int
    names: list[str]
    types: list[str]
    frequency_hz: float = 0.0

    def __post_init__(self) -> None:
        self._struct = struct.Struct(">B" + "".join(TYPE_FORMAT[t] for t in self.types))

    @property
    def size(self) -> int:
        return self._struct.size

    def pack(self, values: list) -> bytes:
        """Data-package payload: recipe id, then each value (vectors as sequences)."""
        flat: list = [self.recipe_id]
        for t, v in zip(self.types, values):
            if t in VECTOR_LEN:
                flat.extend(v)
            else:
                flat.append(v)
        return self._struct.pack(*flat)

    def unpack(self, payload: bytes) -> dict:
        """Data-package payload (recipe id included) -> {name: value}; raises struct.error on a bad size."""
        flat = self._struct.unpack(payload)
        out, i = {}, 1
        for name, t in zip(self.names, self.types):
            n = VECTOR_LEN.get(t, 1)
            out[name] = tuple(flat[i : i + n]) if n > 1 else flat[i]
            i += n
        return out


def parse_names(payload: bytes) -> list[str]:
    """Comma-separated variable names (ur_rtde ends the list with a comma)."""
    return [n for n in payload.decode("ascii", errors="replace").strip().split(",") if n]


def recipe_reply(recipe_id: int, types: list[str]) -> bytes:
    return struct.pack(">B", recipe_id) + ",".join(types).encode("ascii")


def text_message(text: str, source: str = "glovity-twin", warning_level: int = 1) -> bytes:
    """Protocol-2 text message payload: len + message, len + source, warning level (0 exception .. 3 info)."""
    t, s = text.encode()[:255], source.encode()[:255]
    return bytes([len(t)]) + t + bytes([len(s)]) + s + bytes([warning_level])
