#!/usr/bin/env python3
"""Print the glove's serial port for `make deploy` and `make repl`.

The glove is the USB device with VID:PID 303a:4001 (MicroPython on the
ESP32-S3's native USB), found with glovity's own device identification
(`glovity.devices.usb.resolve_port`: an assignment saved by
`glovity ports --assign` first, else the single 303a:4001 device). Only USB
descriptors are read; nothing is written to any port. An explicit PORT= on
the make command line never gets here.

Exit 0 with the port on stdout; exit 2 with a one-line error that names the
fix when no glove, or more than one, is connected.

usage: find_glove.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "host" / "src"))


def find() -> str:
    from glovity.devices import usb

    return usb.resolve_port("glove", None, usb.GLOVE, "glove", "")


def main() -> int:
    from glovity.errors import GlovityError

    try:
        port = find()
    except GlovityError as exc:
        text = str(exc).replace(", or pass --port PATH", "").replace(" or pass --port PATH", "").rstrip(". ")
        print(
            f"error: {text}. With make, name the glove's port: make deploy PORT=/dev/ttyACM0 (or make repl PORT=...)",
            file=sys.stderr,
        )
        return 2
    print(port)
    return 0


if __name__ == "__main__":
    sys.exit(main())
