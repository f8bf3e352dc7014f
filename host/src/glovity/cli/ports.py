"""`glovity ports [--assign ...]`: which serial port is which device, and saving the role of each adapter.

The U2D2, the FT300's and the RH56's USB-RS485 adapters all carry FTDI ids; `--assign` saves, once,
which adapter (by USB serial number) plays which role, so every command then finds each device
without writing a byte to any adapter (`glovity.devices.usb.resolve_port`).
"""

from __future__ import annotations

import argparse
import json
import sys

from glovity.cli import _args as A

DESCRIPTION = """\
List every serial port with its USB VID:PID, serial number and description, the device role
saved for it, and what it is likely to be. Only the USB descriptors are read: no adapter is
opened or written to.

--probe also says what answers on each port: the port is opened exclusively (a port another
program holds is reported with its PID) and asked, with requests that only read, who is there
(glove PING, FT300 Modbus read of register 500 after listening for its stream, XL330 ping, RH56
ERROR read). Without PORTs only adapters with a Glovity USB id or a saved role are probed.
  glovity ports --probe                          every Glovity adapter
  glovity ports --probe /dev/pts/5 /dev/pts/6    these ports (e.g. twins)

--assign saves which adapter is which device, by USB serial number (under $GLOVITY_HOME,
default ~/.local/share/glovity/ports.json); commands then find each device by its role.
Roles: glove, forearm (the U2D2), ft300, rh56.
  glovity ports --assign                               ask, role by role (a terminal)
  glovity ports --assign forearm=A12B3C ft300=/dev/ttyUSB1   for scripts: ROLE=SERIAL or ROLE=PORT
Other roles keep their saved adapters; an adapter moves to its new role."""


def _assignment(text: str) -> tuple[str, str]:
    from glovity.devices.usb import ROLES

    role, sep, value = text.partition("=")
    role = role.strip().lower()
    if not sep or not value.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected ROLE=SERIAL or ROLE=PORT (roles: {', '.join(ROLES)})")
    if role not in ROLES:
        raise argparse.ArgumentTypeError(f"{text!r}: unknown role {role!r} (roles: {', '.join(ROLES)})")
    return role, A.text(256)(value.strip())


A._mark(_assignment, "text")


def ports_table(rows: list[dict]) -> str:
    """The port list as text (also what `glovity doctor` prints first). With `--probe`, rows carry `answers`."""
    if not rows:
        return "no serial ports found (plug the devices in; `ls /dev/ttyACM* /dev/ttyUSB*`)"
    probed = any("answers" in r for r in rows)
    head = ("port", "VID:PID", "serial", "role", "likely", *(("answers",) if probed else ()), "description")
    cells = [
        (
            r["port"],
            r["vid_pid"] or "-",
            r["serial"] or "-",
            r["role"] or "-",
            r["likely"],
            *((_answer_text(r.get("answers")),) if probed else ()),
            r["description"] or "-",
        )
        for r in rows
    ]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head[:-1])]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)) + "  " + head[-1]]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) + "  " + row[-1] for row in cells]
    return "\n".join(lines)


def _serial_of(value: str, rows: list[dict]) -> dict:
    """The connected adapter named by its USB serial number or its port path."""
    from glovity.errors import ConfigError

    for r in rows:
        if value in (r["serial"], r["port"]):
            if not r["serial"]:
                raise ConfigError(
                    f"{r['port']} reports no USB serial number, so it cannot be assigned a role; "
                    "pass --port PATH to the commands instead"
                )
            return r
    seen = ", ".join(f"{r['port']} (serial {r['serial']})" for r in rows if r["vid_pid"]) or "none"
    raise ConfigError(f"no connected adapter has USB serial number or port {value!r} (USB serial ports: {seen})")


def _ask(rows: list[dict], current: dict[str, dict]) -> list[tuple[str, str]]:
    """Role by role, the number of the port that is that device (Enter keeps what is saved)."""
    from glovity.devices.usb import ROLES

    print(ports_table(rows))
    print()
    for i, r in enumerate(rows, 1):
        print(f"  {i}. {r['port']}  serial {r['serial'] or '-'}  {r['likely']}")
    picks = []
    for role in ROLES:
        now = current.get(role, {}).get("serial")
        while True:
            answer = input(f"which number is the {role}? (Enter: {'keep ' + now if now else 'not connected'}) ").strip()
            if not answer:
                break
            if answer.isdigit() and 1 <= int(answer) <= len(rows):
                picks.append((role, rows[int(answer) - 1]["port"]))
                break
            print(f"  answer 1..{len(rows)}, or Enter")
    return picks


def _ports(args) -> int:
    from glovity.devices import usb
    from glovity.errors import ConfigError

    rows = usb.inventory()
    if args.probe is not None:
        if args.assign is not None:
            raise ConfigError("--probe and --assign: give one of them")
        rows = _probe(rows, args.probe)
    if args.assign is None:
        if args.json:
            print(json.dumps({"ports": rows, "assignments": usb.load_assignments()}))
        else:
            print(ports_table(rows))
        return 0
    current = usb.load_assignments()
    picks = args.assign or _ask(rows, current)
    roles = [r for r, _ in picks]
    if len(set(roles)) != len(roles):
        raise ConfigError(f"--assign: a role is given twice ({', '.join(roles)})")
    new = {k: dict(v) for k, v in current.items()}
    chosen: dict[str, str] = {}
    for role, value in picks:
        r = _serial_of(value, rows)
        if r["serial"] in chosen:
            raise ConfigError(
                f"--assign: adapter {r['serial']} ({r['port']}) given for both {chosen[r['serial']]} and {role}"
            )
        chosen[r["serial"]] = role
        if role not in r["candidate_roles"]:
            print(
                f"glovity: warning: {r['port']} ({r['vid_pid']}, {r['likely']}) is not an adapter the {role} "
                "driver looks for; assigned as you asked",
                file=sys.stderr,
            )
        for other in [k for k, v in new.items() if v.get("serial") == r["serial"] and k != role]:
            del new[other]  # one adapter, one role
        new[role] = {"serial": r["serial"], "vid_pid": r["vid_pid"], "description": r["description"]}
    if args.dry_run:
        print(json.dumps({"would_save": new, "saved": False}) if args.json else _plan(new, saved=None))
        return 0
    path = usb.save_assignments(new)
    if args.json:
        print(json.dumps({"saved": path, "assignments": new}))
    else:
        print(_plan(new, saved=path))
    return 0


def _answer_text(a: dict | None) -> str:
    if a is None:
        return "-"
    if a.get("skipped"):
        return f"not probed ({a['skipped']})"
    if not a["answered"]:
        return a.get("problem") or "nothing answered"
    return a["what"] + (f"; PROBLEM: {a['problem']}" if a.get("problem") else "")


def _probe(rows: list[dict], ports: list[str]) -> list[dict]:
    """Each port's rows with `answers`: the first device that identified itself to a read-only request
    (devices.identify.probe_port). Without ports named, only adapters with a Glovity USB id or a saved
    role are probed (nothing is sent to an unknown serial device); ports named are probed whatever they
    are (a twin's pseudo-terminal, for instance)."""
    from glovity.devices.identify import probe_port
    from glovity.devices.usb import ROLES

    by_port = {r["port"]: r for r in rows}
    out = []
    targets = ports or [r["port"] for r in rows]
    for port in targets:
        row = dict(by_port.get(port) or _bare_row(port))
        roles = [row["role"]] if row.get("role") else list(row.get("candidate_roles") or [])
        if not ports and not roles:
            row["answers"] = {"skipped": "no Glovity USB id; name it: --probe PORT"}
        else:
            ident = probe_port(port, roles or list(ROLES))
            row["answers"] = (
                ident.as_dict()
                if ident is not None
                else {"answered": False, "what": "", "problem": "no Glovity device answered", "role": None}
            )
        out.append(row)
    return out


def _bare_row(port: str) -> dict:
    import os

    if not os.path.exists(port):
        from glovity.errors import ConfigError

        raise ConfigError(f"--probe: {port} does not exist (serial ports: see `glovity ports`)")
    return {
        "port": port,
        "vid_pid": None,
        "serial": None,
        "description": None,
        "manufacturer": None,
        "role": None,
        "candidate_roles": [],
        "likely": "not a USB serial port (a pseudo-terminal or a built-in UART)",
    }


def _plan(roles: dict[str, dict], saved: str | None) -> str:
    lines = [f"  {role:8} USB serial {v['serial']}  ({v.get('vid_pid') or '-'})" for role, v in sorted(roles.items())]
    head = f"saved to {saved}:" if saved else "dry run, nothing saved; would save:"
    return "\n".join([head, *(lines or ["  (no assignments)"])])


def register(cli) -> None:
    p = cli.add_command(
        "ports",
        help="list serial ports and which device each is; save which adapter is which (--assign)",
        description=DESCRIPTION,
    )
    p.add_argument(
        "--assign",
        nargs="*",
        type=_assignment,
        metavar="ROLE=SERIAL",
        default=None,
        help="save role -> adapter assignments; without values: ask role by role",
    )
    p.add_argument(
        "--probe",
        nargs="*",
        type=A.PORT,
        metavar="PORT",
        default=None,
        help="also say what answers on each port, with read-only requests (PING, Modbus read, XL330 ping, RH56 "
        "read); without PORTs: every adapter with a Glovity USB id or saved role",
    )
    p.add_argument("--dry-run", action="store_true", help="change nothing: show what --assign would save")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_ports)
