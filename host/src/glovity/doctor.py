"""`glovity doctor`: is this machine ready to run the rig, and if not, the exact fix for each problem.

For every device it is asked about (explicit ports, a rig config, or, with neither, every adapter
`glovity ports` lists with a Glovity USB id or a saved role), it checks in order:

1. found: the port (explicit, from the config, the role saved by `glovity ports --assign`, or the one
   USB VID:PID match: `devices.usb.resolve_port`, the drivers' own rule);
2. permissions: the device node's owner, group and mode against this user (root, owner, group
   membership such as dialout, or other), telling apart "not in dialout" from "added to dialout but
   this login predates it";
3. free: no other program holds the port's exclusive lock (`devices.ports.lock_holders`);
4. USB latency timer of an FTDI adapter against the driver's limit (`usb.check_latency_timer`);
5. identity, read-only (`devices.identify`): the glove's PING/VERSION against this host's protocol,
   the FT300's register 500, each XL330's ping, the RH56's ERROR register, the UR dashboard;
6. the rig config's validity, with the runtime's own loader (`runtime.rig_config.load_rig_config`):
   valid here exactly when `glovity teleop` accepts it; its ports are resolved with the runtime's
   `resolve_port_spec` (a path, "usb:VID:PID", a USB serial number, "twin", or left out).

Exit codes (`DoctorReport.exit_code`): 0 every check passed, 1 a problem, 2 a refused rig config.

`run_doctor(DoctorOptions(...)) -> DoctorReport`: `.checks` (name, ok, detail, fix), `.ok`, `.as_dict()`.
Nothing is written to any device (see devices/identify.py for the requests each probe sends).
"""

from __future__ import annotations

import grp
import os
import pwd
import stat
from dataclasses import dataclass, field

ROLE_DEVICE = {"glove": "glove", "forearm": "forearm (U2D2)", "ft300": "Robotiq FT300", "rh56": "RH56 hand"}
SERIAL_GROUPS = ("dialout", "uucp", "tty")
DIALOUT_FIX = "sudo usermod -aG dialout {user}, then log out and back in (or reboot)"


@dataclass
class Check:
    name: str  # "ft300 /dev/ttyUSB1: latency timer"
    ok: bool
    detail: str  # one line: what was found
    fix: str | None = None  # one line: exactly what to do (only when not ok)
    role: str | None = None
    kind: str = ""  # found, permissions, free, latency, identity, config, inventory, software, priority

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "ok": self.ok,
            "detail": self.detail,
            "fix": self.fix,
            "role": self.role,
            "kind": self.kind,
        }


@dataclass
class User:
    """Who the checks are for (the current user by default; tests pass another to simulate one)."""

    uid: int
    gids: frozenset[int]  # the groups of this process (what the kernel checks)
    name: str
    listed_in: frozenset[int] = frozenset()  # groups that list the user in the group database

    @classmethod
    def current(cls) -> User:
        uid = os.geteuid()
        try:
            name = pwd.getpwuid(uid).pw_name
        except KeyError:
            name = str(uid)
        gids = frozenset({*os.getgroups(), os.getegid()})
        listed = frozenset(g.gr_gid for g in grp.getgrall() if name in g.gr_mem)
        try:
            listed |= {pwd.getpwuid(uid).pw_gid}
        except KeyError:
            pass
        return cls(uid, gids, name, listed)


@dataclass
class DoctorOptions:
    ports: dict[str, str] = field(default_factory=dict)  # role -> port given on the command line
    arm_host: str | None = None
    config: str | None = None  # a rig config (TOML)
    user: User | None = None
    sysfs_root: str | None = None  # for tests: a fake /sys/bus/usb-serial/devices
    identify: bool = True


@dataclass
class DoctorReport:
    checks: list[Check]
    inventory: list[dict]
    config_ok: bool = True  # False: the rig config was refused (`glovity doctor` exits 2, as teleop would)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def exit_code(self) -> int:
        """0 when every check passed, 2 when the rig config was refused (bad input), else 1."""
        return 0 if self.ok else (2 if not self.config_ok else 1)

    @property
    def problems(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def as_dict(self) -> dict:
        return {
            "ok": self.ok,
            "exit_code": self.exit_code,
            "problems": len(self.problems),
            "checks": [c.as_dict() for c in self.checks],
            "ports": self.inventory,
        }

    def lines(self) -> list[str]:
        out = []
        for c in self.checks:
            out.append(f"  {'ok  ' if c.ok else 'FAIL'}  {c.name}: {c.detail}")
            if not c.ok and c.fix:
                out.append(f"        fix: {c.fix}")
        n = len(self.problems)
        out.append(
            "all checks passed" if not n else f"{n} problem{'s' if n > 1 else ''} found (each with its fix above)"
        )
        return out


# -- permissions ----------------------------------------------------------------------------------------


def _group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _owner_name(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def check_permissions(port: str, user: User, st: os.stat_result | None = None, role: str | None = None) -> Check:
    """Can `user` read and write the device node? The fix names the group to join, or the mode to set."""
    name = f"{role + ' ' if role else ''}{port}: permissions"
    try:
        st = st if st is not None else os.stat(port)
    except OSError as exc:
        return Check(name, False, f"cannot stat {port}: {exc.strerror or exc}", "check the path", role, "permissions")
    mode = st.st_mode
    group = _group_name(st.st_gid)
    desc = f"{stat.filemode(mode)} {_owner_name(st.st_uid)}:{group}"
    rw_user = mode & stat.S_IRUSR and mode & stat.S_IWUSR
    rw_group = mode & stat.S_IRGRP and mode & stat.S_IWGRP
    rw_other = mode & stat.S_IROTH and mode & stat.S_IWOTH
    if user.uid == 0:
        return Check(name, True, f"{desc}; running as root", None, role, "permissions")
    if st.st_uid == user.uid and rw_user:
        return Check(name, True, f"{desc}; you own it", None, role, "permissions")
    if st.st_gid in user.gids and rw_group:
        return Check(name, True, f"{desc}; you are in group {group}", None, role, "permissions")
    if rw_other:
        return Check(name, True, f"{desc}; readable and writable by everyone", None, role, "permissions")
    if rw_group and st.st_gid in user.listed_in:
        return Check(
            name,
            False,
            f"{desc}; you were added to group {group}, but this login session started before that",
            f"log out and back in (or run `newgrp {group}`) so the new group takes effect",
            role,
            "permissions",
        )
    if rw_group:
        return Check(
            name,
            False,
            f"{desc}; {user.name} is not in group {group}, which owns the port",
            DIALOUT_FIX.format(user=user.name).replace("dialout", group),
            role,
            "permissions",
        )
    return Check(
        name,
        False,
        f"{desc}; the group cannot read and write it",
        f"sudo chmod 660 {port} && sudo chgrp dialout {port} (permanent: a udev rule "
        'SUBSYSTEM=="tty", GROUP="dialout", MODE="0660"), and be in dialout: ' + DIALOUT_FIX.format(user=user.name),
        role,
        "permissions",
    )


# -- the rig config ----------------------------------------------------------------------------------------


# Rig config sections -> doctor's roles (the runtime's config calls the RH56 "hand").
SECTION_ROLE = {"glove": "glove", "hand": "rh56", "ft300": "ft300", "forearm": "forearm", "arm": "arm"}
ROLE_SECTION = {role: section for section, role in SECTION_ROLE.items()}


def _settings_of(obj) -> dict:
    keys = ("baud", "servo_ids", "slave_id", "hand_id", "host")
    return {k: getattr(obj, k) for k in keys if getattr(obj, k, None) is not None}


def config_fix(path: str, message: str) -> str:
    """The exact edit for a refused rig config, from the runtime's one-line message (which names the field)."""
    import re

    msg = message[len(path) + 2 :] if message.startswith(f"{path}: ") else message
    m = re.match(r"unknown config (field|section) (\S+)", msg)
    if m:
        return f"remove or rename {m.group(2)} in {path} (the valid {m.group(1)}s are listed above)"
    if "is not valid TOML" in msg:
        return f"fix the TOML syntax of {path} at the line and column named"
    m = re.match(r"([a-z_][a-z0-9_.]*|\[[a-z_]+\]): ", msg)
    if m:
        return f"edit {m.group(1)} in {path}: use one of the allowed values named above"
    return f"edit {path} as the message says"


def check_config(path: str) -> tuple[list[Check], dict[str, dict]]:
    """The rig config's validity, with the runtime's own loader (`rig_config.load_rig_config`: valid for
    doctor exactly when it is valid for `glovity teleop`), and, per device present, its settings (the port
    spec, hand_id, baud, host, ...). A refused config is one check of kind "config" (exit 2)."""
    from glovity.errors import ConfigError
    from glovity.runtime.rig_config import load_rig_config

    try:
        cfg = load_rig_config(path)
    except ConfigError as exc:
        return [Check(f"config {path}", False, str(exc), config_fix(path, str(exc)), None, "config")], {}
    devices: dict[str, dict] = {}
    for section, role in SECTION_ROLE.items():
        sec = getattr(cfg, section, None)
        if sec is None:
            continue
        settings = _settings_of(getattr(sec, "config", None))
        settings["section"], settings["config"] = section, path
        settings["spec"] = sec.port  # rig_config.PortSpec: path, usb, serial, twin or auto
        if role == "arm":
            settings["host"] = "twin" if sec.port.kind == "twin" else sec.port.value
        devices[role] = settings
    return [Check(f"config {path}", True, f"valid ({cfg.summary()})", None, None, "config")] + check_software(
        cfg
    ) + check_priority(cfg.rig.priority), devices


def check_priority(priority: str, probe=None) -> list[Check]:
    """Whether the CPU priority the config asks for (`[rig] priority`) is granted, asked for on a throwaway
    thread (glovity.priority.probe); refused, the rig runs as it was and its latency tail grows on a loaded
    machine. `probe` is for tests."""
    if priority == "normal":
        return []
    from glovity import priority as P

    ok, detail = (probe or P.probe)(priority)
    fix = None
    if not ok:
        item = f"rtprio {P.RT_PRIORITY}" if priority == "realtime" else f"nice {P.HIGH_NICE}"
        fix = (
            f"allow it: add the line '@dialout - {item}' to /etc/security/limits.d/99-glovity.conf and log in "
            'again (or run as root); or set [rig] priority = "normal" in the config'
        )
    return [Check(f"priority {priority}", ok, detail, fix, None, "priority")]


def check_software(cfg) -> list[Check]:
    """The optional packages this rig config needs (the extras of host/pyproject.toml), found without
    importing them: MuJoCo for the world twin, ur_rtde for the UR5e (twin or real), openvr for a Vive."""
    import importlib.util

    need = []
    if cfg.twin is not None and cfg.twin.kind == "world":
        need.append(("mujoco", "sim", "the world twin (`glovity twin world`)"))
    if cfg.arm is not None:
        need.append(("rtde_control", "ur", "the UR5e driver (ur_rtde)"))
    tracker = getattr(cfg, "tracker", None)
    if tracker is not None and getattr(tracker, "source", None) == "vive":
        need.append(("openvr", "vive", "the Vive tracker (SteamVR's openvr)"))
    out = []
    for module, extra, what in need:
        found = importlib.util.find_spec(module) is not None
        out.append(
            Check(
                f"software {module}",
                found,
                f"installed, for {what}" if found else f"not installed: {what} needs it",
                None
                if found
                else f"pip install -e 'host[{extra}]' (from the repository; or pip install 'glovity[{extra}]')",
                None,
                "software",
            )
        )
    return out


# -- one serial device -------------------------------------------------------------------------------------------


def _latency_limit(role: str) -> int | None:
    from glovity.devices.forearm.bus import ForearmConfig
    from glovity.devices.ft300.driver import FT300Config

    return {
        "forearm": ForearmConfig().max_latency_timer_ms,
        "ft300": FT300Config().max_latency_timer_ms,
        "rh56": 2,
    }.get(role)


def _resolve(role: str, explicit: str | None, settings: dict | None = None) -> tuple[str | None, Check]:
    """The port to check: a rig config's port spec through the runtime's own resolution
    (`runtime.resolve_port_spec`: a path, "usb:VID:PID", a USB serial number, or left out: the saved role,
    else the one VID:PID match; USB descriptors only, nothing written), or a port given on the command line."""
    from glovity.devices import usb
    from glovity.errors import ConfigError, DeviceNotFound

    spec = (settings or {}).get("spec")
    if explicit is None and spec is not None:
        from glovity.runtime.runtime import resolve_port_spec

        try:
            port = resolve_port_spec(settings["section"], spec)
        except (ConfigError, DeviceNotFound) as exc:
            detail = str(exc).split(". ")[0]  # the runtime's own sentence; the fix below names the config's field
            fix = _not_found_fix(role, f"{settings['section']}.port in {settings.get('config') or 'the config'}")
            return None, Check(f"{role}: found", False, detail, fix, role, "found")
        how = {"path": "given", "usb": f"by USB id {spec.value}", "serial": f"by USB serial number {spec.value}"}
        return port, Check(
            f"{role} {port}: found",
            True,
            f"port {how.get(spec.kind, 'by its saved role or USB id')}",
            None,
            role,
            "found",
        )
    try:
        port = usb.resolve_port(role, explicit, usb.role_ids()[role], ROLE_DEVICE[role])
    except DeviceNotFound as exc:
        return None, Check(f"{role}: found", False, str(exc).split(". ")[0], _not_found_fix(role), role, "found")
    how = "given" if explicit else "by its saved role or USB id"
    if "://" not in port and not os.path.exists(port):
        return None, Check(
            f"{role} {port}: found", False, f"{port} does not exist", _not_found_fix(role), role, "found"
        )
    return port, Check(f"{role} {port}: found", True, f"port {how}", None, role, "found")


def _not_found_fix(role: str, field: str | None = None) -> str:
    return {
        "glove": "plug the glove in (USB-C) and check `glovity ports`; a new board needs `make flash` and `make deploy`",
        "forearm": "plug the U2D2 in and check `glovity ports`; FTDI adapters look alike: `glovity ports --assign`",
        "ft300": "plug the FT300's USB-RS485 adapter in and check `glovity ports`; then `glovity ports --assign`",
        "rh56": "plug the RH56's USB-RS485 adapter in and check `glovity ports`; then `glovity ports --assign`",
    }[role] + (f", or fix {field}" if field else f", or pass --{role}-port PATH")


def _probe_kwargs(role: str, settings: dict) -> dict:
    keys = {"forearm": ("baud", "servo_ids"), "ft300": ("slave_id", "baud"), "rh56": ("hand_id", "baud")}.get(role, ())
    out = {k: settings[k] for k in keys if k in settings}
    if "servo_ids" in out:
        out["servo_ids"] = tuple(out["servo_ids"])
    return out


def check_device(role: str, port: str | None, opts: DoctorOptions, settings: dict | None = None) -> list[Check]:
    from glovity.devices import usb
    from glovity.devices.identify import identify
    from glovity.devices.ports import lock_holders

    out: list[Check] = []
    spec = (settings or {}).get("spec")
    if port is None and spec is not None and spec.kind == "twin":
        return [
            Check(
                f"{role}: found",
                True,
                "on the twin (`glovity teleop` starts `glovity twin world`); to check the twin's device, run "
                "doctor with its port (the twin's start-up line names it)",
                None,
                role,
                "found",
            )
        ]
    port, found = _resolve(role, port, settings)
    out.append(found)
    if port is None:
        return out
    perm = check_permissions(port, opts.user or User.current(), role=role)
    out.append(perm)
    holders = lock_holders(port)
    if holders:
        who = "; ".join(f"PID {pid} ({cmd})" for pid, cmd in holders)
        out.append(
            Check(
                f"{role} {port}: free",
                False,
                f"in use by {who}",
                f"stop that program (kill {holders[0][0]} if it is stuck), then run `glovity doctor` again",
                role,
                "free",
            )
        )
    else:
        out.append(Check(f"{role} {port}: free", True, "no other program holds it", None, role, "free"))
    limit = _latency_limit(role)
    if limit is not None:
        path = usb.latency_timer_path(port, opts.sysfs_root)
        warning = usb.check_latency_timer(port, limit, ROLE_DEVICE[role], sysfs_root=opts.sysfs_root)
        if warning:
            detail, _, fix = warning.partition(". Fix: ")
            out.append(Check(f"{role} {port}: latency timer", False, detail, fix or None, role, "latency"))
        elif path is None:
            out.append(
                Check(
                    f"{role} {port}: latency timer",
                    True,
                    "not a USB serial adapter (no latency timer)",
                    None,
                    role,
                    "latency",
                )
            )
        else:
            out.append(Check(f"{role} {port}: latency timer", True, f"at most {limit} ms", None, role, "latency"))
    if opts.identify and perm.ok and not holders:
        ident = identify(role, port, **_probe_kwargs(role, settings or {}))
        ok = ident.answered and ident.problem is None
        detail = ident.what if ok else (ident.problem or ident.what or "no answer")
        if ok and ident.details.get("note"):
            detail += f" ({ident.details['note']})"
        out.append(Check(f"{role} {port}: identity", ok, detail, None if ok else ident.fix, role, "identity"))
    return out


def check_arm(host: str) -> Check:
    from glovity.devices.identify import identify_arm

    ident = identify_arm(host)
    ok = ident.answered and ident.problem is None
    return Check(
        f"arm {host}: identity", ok, ident.what if ok else ident.problem or "no answer", ident.fix, "arm", "identity"
    )


# -- everything ---------------------------------------------------------------------------------------------------


def run_doctor(opts: DoctorOptions) -> DoctorReport:
    from glovity.devices import usb

    checks: list[Check] = []
    inventory = usb.inventory()
    glovity_ports = [r for r in inventory if r["candidate_roles"] or r["role"]]
    checks.append(
        Check(
            "serial ports",
            True,
            f"{len(inventory)} found, {len(glovity_ports)} with a Glovity device's USB id or a saved role",
            None,
            None,
            "inventory",
        )
    )
    settings: dict[str, dict] = {}
    if opts.config:
        cchecks, settings = check_config(opts.config)
        checks += cchecks
    roles: dict[str, str | None] = {}  # role -> a port given on the command line, or None (the config's, or found)
    for role in ("glove", "forearm", "ft300", "rh56"):
        if role in opts.ports:
            roles[role] = opts.ports[role]
        elif role in settings:
            roles[role] = None
    arm_host = opts.arm_host or (settings.get("arm") or {}).get("host")
    if arm_host == "twin":
        checks.append(Check("arm: found", True, "on the twin (`glovity teleop` starts it)", None, "arm", "found"))
        arm_host = None
    if not roles and not opts.config and not opts.ports and not opts.arm_host:
        # nothing named: every role whose adapter is connected (by saved role, else by USB id)
        for r in inventory:
            for role in [r["role"]] if r["role"] else r["candidate_roles"]:
                if role and role not in roles:
                    roles[role] = None
    if not roles and not arm_host and not opts.config:
        checks.append(
            Check(
                "devices",
                False,
                "no Glovity device found: no serial port carries a Glovity USB id or a saved role",
                "plug the devices in and run `glovity ports`; or name them: `glovity doctor --glove-port P ...` "
                "or `glovity doctor --config rig.toml`",
                None,
                "found",
            )
        )
    for role, port in roles.items():
        checks += check_device(role, port, opts, settings.get(role))
    if arm_host and opts.identify:  # --no-identify: nothing is sent, the UR's dashboard included
        checks.append(check_arm(str(arm_host)))
    return DoctorReport(checks, inventory, config_ok=not any(c.kind == "config" and not c.ok for c in checks))
