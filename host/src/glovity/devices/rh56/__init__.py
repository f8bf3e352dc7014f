"""Inspire RH56 dexterous hand: pure codec, RS-485 driver, bus scheduler, pty twin."""

from glovity.devices.rh56.bus import FrameClock, HandBus, HandBusConfig, HandFeedback
from glovity.devices.rh56.driver import RH56, RH56Config, RH56Error, RH56Fault, RH56Timeout

__all__ = [
    "RH56",
    "RH56Config",
    "HandBus",
    "HandBusConfig",
    "HandFeedback",
    "FrameClock",
    "RH56Error",
    "RH56Fault",
    "RH56Timeout",
]
