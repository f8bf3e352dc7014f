"""`glovity glove monitor|selftest|config|repl`: talk to the glove through GloveLink."""

from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager

FINGERS = ("index", "middle", "ring", "little")
IMUS = ("hand", "thumb", "index", "middle", "ring", "little")
ERMS = ("thumb", "index", "middle", "ring", "little")


def add_port_args(p) -> None:
    p.add_argument("--port", help="glove serial port or pyserial URL (default: find by USB VID:PID 303a:4001)")
    p.add_argument(
        "--twin",
        action="store_true",
        help="start the glove twin (real firmware on emulated sensors) in-process and use it",
    )


@contextmanager
def open_link(args, **cfg):
    """GloveLink on --port, or on an in-process glove twin with --twin."""
    from glovity.devices.glove.link import GloveLink, GloveLinkConfig

    twin = None
    port = args.port
    if getattr(args, "twin", False):
        from glovity.devices.glove.twin import GloveTwin

        twin = GloveTwin()
        port = twin.start()
    link = GloveLink(GloveLinkConfig(port=port, **cfg))
    try:
        link.connect()
        yield link
    finally:
        link.close()
        if twin is not None:
            twin.stop()


def render_table(state, stats) -> str:
    lines = []
    lines.append(
        f"glove on {stats['port']}   rate {stats['rate_hz']:7.1f} Hz   frames {stats['frames']}   "
        f"drops {stats['drops']} (crc {stats['crc_errors']})   gaps {stats['gaps']}   "
        f"reconnects {stats['reconnects']}"
    )
    lat = stats.get("latency_ms_p99")
    lines.append(
        f"arrival jitter p50/p99 {stats.get('latency_ms_p50')}/{lat} ms   {'STALE' if stats['stale'] else 'live'}"
    )
    if state is None:
        lines.append("(no state yet)")
        return "\n".join(lines)
    lines.append("")
    lines.append("finger     bend_deg")
    for name, b in zip(FINGERS, state.bend_deg):
        lines.append(f"  {name:<8} {b:8.2f}")
    lines.append(
        f"  thumb    bend {state.thumb_bend_deg:8.2f}   rotation {state.thumb_rot_deg:8.2f}"
        f"   drift <= {state.thumb_rot_drift_deg:5.2f}"
    )
    bar = "#" * int(round(state.pinch * 20))
    lines.append(f"pinch {state.pinch:5.3f} [{bar:<20}]   hall {state.hall_uv / 1000:8.1f} mV")
    lines.append("imu   " + "  ".join(f"{n}:{'ok' if ok else 'FAIL'}" for n, ok in zip(IMUS, state.imu_ok)))
    lines.append("erm   " + "  ".join(f"{n}:{d:4.2f}" for n, d in zip(ERMS, state.erm_duty)))
    lines.append(
        f"loop {state.loop_us} us   overruns {state.overruns}   flags 0x{state.flags:02x}   "
        f"device t {state.t_device_s:10.3f} s"
    )
    return "\n".join(lines)


def monitor(link, duration_s: float | None, as_json: bool, out=None, refresh_s: float = 0.1) -> dict:
    """Live view until duration_s (or Ctrl-C); returns the final stats."""
    out = out or sys.stdout
    t_end = None if duration_s is None else time.monotonic() + duration_s
    last_seq = None
    try:
        while t_end is None or time.monotonic() < t_end:
            if as_json:
                s = link.wait_state(0.2)
                if s is not None and s.seq != last_seq:
                    last_seq = s.seq
                    out.write(json.dumps(s.as_dict()) + "\n")
                    out.flush()
            else:
                time.sleep(refresh_s)
                out.write("\x1b[H\x1b[2J" + render_table(link.latest(), link.stats) + "\n")
                out.flush()
    except KeyboardInterrupt:
        pass
    return link.stats


def _cmd_monitor(args) -> int:
    with open_link(args) as link:
        stats = monitor(link, args.duration_s, args.json)
    if not args.json:
        print(f"\n{stats['states']} states at {stats['rate_hz']} Hz, drops {stats['drops']}, gaps {stats['gaps']}")
    return 0


def _cmd_selftest(args) -> int:
    with open_link(args) as link:
        rep = link.selftest()
    if args.json:
        print(json.dumps(rep))
        return 0 if rep["hall_ok"] and rep["imu_present"] == 63 else 1
    for k, v in rep.items():
        if k in ("imu_present", "imu_sane"):
            v = ", ".join(f"{n}:{'ok' if int(v) >> i & 1 else 'FAIL'}" for i, n in enumerate(IMUS))
        print(f"{k:12} {v}")
    return 0 if rep["hall_ok"] and rep["imu_present"] == 63 else 1


def _cmd_config(args) -> int:
    with open_link(args) as link:
        if args.value is not None:
            value = json.loads(args.value)
            got = link.config_set(args.key, value)
            if args.save:
                link.config_save()
        else:
            got = link.config_get(args.key)
    print(json.dumps({args.key: got}))
    return 0


def _cmd_repl(args) -> int:
    with open_link(args) as link:
        link.repl()
    print("the glove left its loop; the REPL is free (e.g. `mpremote connect PORT repl`)")
    return 0


def register(cli) -> None:
    p = cli.add(
        "glove",
        "monitor",
        help="live decoded glove state",
        description="Show the glove's live state: finger bends, thumb, Hall pinch, IMU health,\n"
        "ERM duties and link statistics (rate, dropped frames, CRC errors, sequence gaps).\n"
        "A refreshing table for people, or one JSON object per state frame with --json.",
    )
    add_port_args(p)
    p.add_argument("--json", action="store_true", help="one JSON object per line instead of the table")
    p.add_argument(
        "--duration-s", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)"
    )
    p.set_defaults(func=_cmd_monitor)

    p = cli.add(
        "glove",
        "selftest",
        help="run the glove's self-test and print the report",
        description="Ask the firmware to run its self-test (IMU presence and sanity, Hall range,\n"
        "ERM channels) and print the STATUS report. Exit code 1 if anything failed.",
    )
    add_port_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_selftest)

    p = cli.add(
        "glove",
        "config",
        help="get or set one firmware config value",
        description="Read a firmware config value by dotted key, or set it with a JSON value.\n"
        "Example: glovity glove config erm.watchdog_ms 250 --save",
    )
    add_port_args(p)
    p.add_argument("key", help="dotted key, e.g. pinch.h_low_uv")
    p.add_argument("value", nargs="?", help="JSON value to set (omit to read)")
    p.add_argument("--save", action="store_true", help="persist to the glove's flash (/config.json)")
    p.set_defaults(func=_cmd_config)

    p = cli.add(
        "glove",
        "repl",
        help="stop the firmware loop and give the REPL back",
        description="Sends the REPL command: ERMs off, the firmware leaves its loop and the\n"
        "MicroPython REPL is free. (`make deploy` does not need this: mpremote's Ctrl-C\n"
        "interrupts a streaming glove, because no host frame ever contains 0x03.)",
    )
    add_port_args(p)
    p.set_defaults(func=_cmd_repl)
