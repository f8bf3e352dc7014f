"""`glovity doctor`: checks this machine and the connected devices, and prints the exact fix for each problem.

The checks themselves are `glovity.doctor`; the port list is `glovity ports`' (devices.usb.inventory).
"""

from __future__ import annotations

import json

from glovity.cli import _args as A

DESCRIPTION = """\
Check that the rig can run: which devices are connected (by USB VID:PID, as `glovity ports` lists
them), serial permissions (the device node's owner, group and mode; dialout membership), that no
other program holds a port, the FTDI adapters' USB latency timer, each device's identity with a
request that only reads (the glove's PING/VERSION against this host's protocol, the FT300's
register 500, each XL330's ping, the RH56's ERROR register, the UR dashboard) and the rig
config's validity. Every problem is printed with its fix. Nothing is written to any device.

Which devices: those named (--glove-port, --forearm-port, --ft300-port, --rh56-port, --arm-host),
else those of --config, else every adapter with a Glovity USB id or a role saved by
`glovity ports --assign`.

Exit 0 when every check passed, 1 otherwise, 2 for a bad argument or a rig config that `glovity teleop`
would refuse (the field named, with the edit to make)."""


def _doctor(args) -> int:
    from glovity.cli.ports import ports_table
    from glovity.doctor import DoctorOptions, run_doctor

    ports = {
        role: getattr(args, f"{role}_port")
        for role in ("glove", "forearm", "ft300", "rh56")
        if getattr(args, f"{role}_port")
    }
    report = run_doctor(
        DoctorOptions(ports=ports, arm_host=args.arm_host, config=args.config, identify=not args.no_identify)
    )
    if args.json:
        print(json.dumps(report.as_dict()))
    else:
        print(ports_table(report.inventory))
        print()
        print("glovity doctor")
        print("\n".join(report.lines()))
    return report.exit_code


def register(cli) -> None:
    p = cli.add_command(
        "doctor",
        help="check permissions, adapters, devices and the rig config; print each fix",
        description=DESCRIPTION,
    )
    p.add_argument(
        "--config", type=A.existing_file, default=None, help="a rig config (TOML) to check and take ports from"
    )
    for role, what in (
        ("glove", "the glove"),
        ("forearm", "the U2D2"),
        ("ft300", "the FT300's adapter"),
        ("rh56", "the RH56's adapter"),
    ):
        p.add_argument(f"--{role}-port", type=A.PORT, default=None, metavar="PATH", help=f"port of {what}")
    p.add_argument(
        "--arm-host", type=A.PORT, default=None, metavar="HOST", help="the UR5e's address (a twin: 127.0.0.x)"
    )
    p.add_argument("--no-identify", action="store_true", help="skip the identity checks (send nothing to any device)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_doctor)
