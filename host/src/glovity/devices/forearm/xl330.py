"""Dynamixel XL330-M288-T facts as data: control table, units, codes, error bits.

Source: devices.md section 2 (ROBOTIS e-Manual XL330 page). Used by the driver
(bus.py) and by the twin (twin.py) so both agree on one table.
"""

from __future__ import annotations

from dataclasses import dataclass

MODEL_NUMBER = 1200
FIRMWARE_VERSION = 52  # what the twin reports; the driver does not depend on it

PULSES_PER_REV = 4096
DEG_PER_PULSE = 360.0 / PULSES_PER_REV  # 0.08789 deg
RETURN_DELAY_UNIT_US = 2.0
# Goal/Present Current unit: the table says 1 mA, a description block says 2.69 mA.
# UNCONFIRMED on hardware; ForearmConfig.current_unit_ma overrides it.
CURRENT_UNIT_MA = 1.0
CURRENT_LIMIT_MAX = 1750
POSITION_MAX = 4095
EXTENDED_POSITION_LIMIT = 1_048_575  # modes 4/5 goal position range (+-256 rev)


@dataclass(frozen=True)
class Item:
    name: str
    address: int
    size: int
    access: str  # "R" or "RW"
    eeprom: bool = False
    default: int = 0
    signed: bool = False


_ITEMS = [
    Item("model_number", 0, 2, "R", True, MODEL_NUMBER),
    Item("model_information", 2, 4, "R", True, 0),
    Item("firmware_version", 6, 1, "R", True, FIRMWARE_VERSION),
    Item("id", 7, 1, "RW", True, 1),
    Item("baud_rate", 8, 1, "RW", True, 1),
    Item("return_delay_time", 9, 1, "RW", True, 250),
    Item("drive_mode", 10, 1, "RW", True, 0),
    Item("operating_mode", 11, 1, "RW", True, 3),
    Item("secondary_id", 12, 1, "RW", True, 255),
    Item("protocol_type", 13, 1, "RW", True, 2),
    Item("homing_offset", 20, 4, "RW", True, 0, True),
    Item("moving_threshold", 24, 4, "RW", True, 10),
    Item("temperature_limit", 31, 1, "RW", True, 70),
    Item("max_voltage_limit", 32, 2, "RW", True, 70),
    Item("min_voltage_limit", 34, 2, "RW", True, 35),
    Item("pwm_limit", 36, 2, "RW", True, 885),
    Item("current_limit", 38, 2, "RW", True, 1750),
    Item("velocity_limit", 44, 4, "RW", True, 445),
    Item("max_position_limit", 48, 4, "RW", True, 4095),
    Item("min_position_limit", 52, 4, "RW", True, 0),
    Item("startup_configuration", 60, 1, "RW", True, 0),
    Item("pwm_slope", 62, 1, "RW", True, 140),
    Item("shutdown", 63, 1, "RW", True, 53),
    Item("torque_enable", 64, 1, "RW", False, 0),
    Item("led", 65, 1, "RW", False, 0),
    Item("status_return_level", 68, 1, "RW", False, 2),
    Item("registered_instruction", 69, 1, "R", False, 0),
    Item("hardware_error_status", 70, 1, "R", False, 0),
    Item("velocity_i_gain", 76, 2, "RW", False, 1600),
    Item("velocity_p_gain", 78, 2, "RW", False, 180),
    Item("position_d_gain", 80, 2, "RW", False, 0),
    Item("position_i_gain", 82, 2, "RW", False, 0),
    Item("position_p_gain", 84, 2, "RW", False, 400),
    Item("bus_watchdog", 98, 1, "RW", False, 0, True),  # -1 = Bus Watchdog Error
    Item("goal_pwm", 100, 2, "RW", False, 885, True),
    Item("goal_current", 102, 2, "RW", False, 1750, True),
    Item("goal_velocity", 104, 4, "RW", False, 0, True),
    Item("profile_acceleration", 108, 4, "RW", False, 0),
    Item("profile_velocity", 112, 4, "RW", False, 0),
    Item("goal_position", 116, 4, "RW", False, 2048, True),
    Item("realtime_tick", 120, 2, "R", False, 0),
    Item("moving", 122, 1, "R", False, 0),
    Item("moving_status", 123, 1, "R", False, 0),
    Item("present_pwm", 124, 2, "R", False, 0, True),
    Item("present_current", 126, 2, "R", False, 0, True),
    Item("present_velocity", 128, 4, "R", False, 0, True),
    Item("present_position", 132, 4, "R", False, 2048, True),
    Item("velocity_trajectory", 136, 4, "R", False, 0, True),
    Item("position_trajectory", 140, 4, "R", False, 0, True),
    Item("present_input_voltage", 144, 2, "R", False, 50),
    Item("present_temperature", 146, 1, "R", False, 30),
    Item("backup_ready", 147, 1, "R", False, 0),
]
_ITEMS += [Item(f"indirect_address_{k + 1}", 168 + 2 * k, 2, "RW", True, 208 + k) for k in range(20)]
_ITEMS += [Item(f"indirect_data_{k + 1}", 208 + k, 1, "RW", False, 0) for k in range(20)]

CONTROL_TABLE: dict[str, Item] = {i.name: i for i in _ITEMS}
BY_ADDRESS: dict[int, Item] = {i.address: i for i in _ITEMS}
TABLE_SIZE = 228
EEPROM_END = 64  # addresses below this are EEPROM (writable only with torque off)

# Addresses the driver uses.
ADDR_MODEL_NUMBER = 0
ADDR_ID = 7
ADDR_BAUD_RATE = 8
ADDR_RETURN_DELAY_TIME = 9
ADDR_OPERATING_MODE = 11
ADDR_CURRENT_LIMIT = 38
ADDR_MAX_POSITION_LIMIT = 48
ADDR_MIN_POSITION_LIMIT = 52
ADDR_TORQUE_ENABLE = 64
ADDR_STATUS_RETURN_LEVEL = 68
ADDR_HARDWARE_ERROR_STATUS = 70
ADDR_BUS_WATCHDOG = 98
ADDR_GOAL_CURRENT = 102
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126
ADDR_PRESENT_POSITION = 132
ADDR_PRESENT_TEMPERATURE = 146
ADDR_MOVING = 122

# Bus Watchdog (98), ROBOTIS e-Manual "Bus Watchdog": 0 = off (and clears the error), 1..127 =
# armed with a timeout of value x 20 ms, -1 = fired ("Bus Watchdog Error"). It watches the interval
# between instruction packets while Torque Enable is 1; when it expires the servo stops and the goal
# registers (100, 102, 104, 116) become read-only (a write is answered with Data Range Error) until
# 98 is written 0.
BUS_WATCHDOG_UNIT_MS = 20
BUS_WATCHDOG_MAX = 127
BUS_WATCHDOG_ERROR = -1
GOAL_ITEMS = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")

# Baud Rate register codes (XL330 variant, devices.md 2.3).
BAUD_CODES = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000}
BAUD_TO_CODE = {v: k for k, v in BAUD_CODES.items()}

# Operating Mode values (devices.md 2.4).
MODE_CURRENT = 0
MODE_VELOCITY = 1
MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
MODE_CURRENT_BASED_POSITION = 5
MODE_PWM = 16
OPERATING_MODES = {
    MODE_CURRENT: "current",
    MODE_VELOCITY: "velocity",
    MODE_POSITION: "position",
    MODE_EXTENDED_POSITION: "extended_position",
    MODE_CURRENT_BASED_POSITION: "current_position",
    MODE_PWM: "pwm",
}
MODE_BY_NAME = {v: k for k, v in OPERATING_MODES.items()}

# Hardware Error Status / Shutdown bits (devices.md 2.5).
HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_MOTOR_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20
HARDWARE_ERROR_BITS = {
    0: "input voltage error",
    2: "overheating",
    3: "motor encoder error",
    4: "electrical shock (or insufficient power)",
    5: "overload",
}


def hardware_error_names(bits: int) -> list[str]:
    """Names of the set Hardware Error Status bits; unknown bits as 'bit N'."""
    return [HARDWARE_ERROR_BITS.get(b, f"bit {b}") for b in range(8) if bits & (1 << b)]


def deg_to_pulse(angle_deg: float) -> int:
    return int(round(angle_deg / DEG_PER_PULSE))


def pulse_to_deg(pulse: int) -> float:
    return pulse * DEG_PER_PULSE


def to_signed(value: int, size: int) -> int:
    bits = 8 * size
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def items_in(address: int, length: int) -> list[Item]:
    """Control-table items that overlap [address, address + length)."""
    end = address + length
    return [i for i in _ITEMS if i.address < end and i.address + i.size > address]
