#!/usr/bin/env python3
"""Write the golden vectors in protocol/vectors/ (run once per protocol change).

Each vector gives a message's arguments (raw wire integers, some deliberately
out of range to pin the clamping), the frame bytes (header, fields, text,
CRC) and the bytes on the wire for its direction. The host tests and the
firmware tests (CPython, MicroPython unix and WebAssembly ports) both check
against these files, so a change on either side that alters a byte fails.
"""

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "host" / "src"))

from glovity.protocol import codec  # noqa: E402

CASES = [
    (
        "state_typical",
        "STATE",
        1,
        dict(
            t_us=123456,
            loop_us=2100,
            overruns=0,
            imu_ok=63,
            flags=0,
            bend_index=4512,
            bend_middle=6020,
            bend_ring=7000,
            bend_little=-150,
            thumb_bend=2500,
            thumb_rot=-1200,
            pinch=2500,
            hall_uv=1650000,
            erm_thumb=0,
            erm_index=128,
            erm_middle=3,
            erm_ring=0,
            erm_little=255,
            thumb_rot_drift=250,
        ),
        None,
    ),
    (
        "state_clamped",
        "STATE",
        65535,
        dict(
            t_us=-5,
            loop_us=70000,
            overruns=99999,
            imu_ok=255,
            flags=300,
            bend_index=99999,
            bend_middle=-99999,
            bend_ring=18001,
            bend_little=-18001,
            thumb_bend=40000,
            thumb_rot=-40000,
            pinch=20000,
            hall_uv=5000000,
            erm_thumb=-1,
            erm_index=256,
            erm_middle=1000,
            erm_ring=-300,
            erm_little=255,
            thumb_rot_drift=99999,
        ),
        None,
    ),
    (
        "state_wrap",
        "STATE",
        0,
        dict(
            t_us=1073741823,
            loop_us=0,
            overruns=65535,
            imu_ok=0,
            flags=13,
            bend_index=0,
            bend_middle=0,
            bend_ring=0,
            bend_little=0,
            thumb_bend=0,
            thumb_rot=0,
            pinch=0,
            hall_uv=0,
            erm_thumb=0,
            erm_index=0,
            erm_middle=0,
            erm_ring=0,
            erm_little=0,
            thumb_rot_drift=0,
        ),
        None,
    ),
    (
        "status_boot",
        "STATUS",
        2,
        dict(
            reason=0,
            imu_present=61,
            imu_sane=60,
            hall_ok=1,
            hall_uv=1649000,
            erm_ok=31,
            loop_hz=100,
            restarts=0,
            free_heap=123456,
        ),
        None,
    ),
    ("log_error", "LOG", 3, dict(level=40), "loop crashed: OSError 116 on imu index"),
    ("log_too_long", "LOG", 4, dict(level=20), "x" * 250),
    (
        "version",
        "VERSION",
        5,
        dict(token=0x0303, proto_major=1, proto_minor=0, fw_major=0, fw_minor=1, fw_patch=0),
        "f412fa6b3c10",
    ),
    ("ack_calibrate", "ACK", 6, dict(cmd_type=71, cmd_seq=3, result=0, value=-1234567), None),
    ("config_value", "CONFIG_VALUE", 7, dict(cmd_seq=9, result=0), "pinch.h_low_uv=1800000"),
    ("ping_with_03", "PING", 3, dict(token=0x0303), None),
    ("haptics", "HAPTICS", 0x1B03, dict(thumb=0, index=3, middle=27, ring=128, little=255), None),
    ("haptics_clamped", "HAPTICS", 9, dict(thumb=-4, index=999, middle=0, ring=0, little=256), None),
    ("config_get", "CONFIG_GET", 10, {}, "pinch.h_low_uv"),
    ("config_set", "CONFIG_SET", 11, {}, "erm.watchdog_ms=200"),
    ("config_save", "CONFIG_SAVE", 12, {}, None),
    ("zero", "ZERO", 13, {}, None),
    ("calibrate_open", "CALIBRATE", 14, dict(step=1), None),
    ("selftest", "SELFTEST", 15, {}, None),
    ("repl", "REPL", 16, dict(magic=codec.CONSTANTS["REPL_MAGIC"]), None),
]


def main() -> int:
    out_dir = HERE / "vectors"
    out_dir.mkdir(exist_ok=True)
    vectors = []
    for name, msg_name, seq, values, text in CASES:
        msg = codec.MESSAGES[msg_name]
        frame = codec.pack(msg_name, seq, values, text or "")
        wire = codec.frame_device(frame) if msg.dir == "device_to_host" else codec.frame_host(frame)
        vectors.append(
            {
                "name": name,
                "message": msg_name,
                "dir": msg.dir,
                "seq": seq,
                "args": [values.get(f.name, 0) for f in msg.fields],
                "text": text,
                "frame_hex": frame.hex(),
                "wire_hex": wire.hex(),
            }
        )
    path = out_dir / "frames.json"
    path.write_text(
        json.dumps({"protocol": [codec.PROTO_MAJOR, codec.PROTO_MINOR], "vectors": vectors}, indent=1) + "\n"
    )
    print(f"wrote {len(vectors)} vectors to {path.relative_to(HERE.parent)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
