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
6. the rig config's validity, every section through its driver's config dataclass.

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
    kind: str = ""  # found, permissions, free, latency, identity, config, inventory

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

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def problems(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def as_dict(self) -> dict:
        return {
            "ok": self.ok,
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
SECTION_ROLE = {"glove": "glove", "hand": "rh56", "rh56": "rh56", "ft300": "ft300", "forearm": "forearm", "arm": "arm"}


def _config_classes() -> dict[str, type]:
    from glovity.devices.arm.driver import URDriverConfig
    from glovity.devices.forearm.bus import ForearmConfig
    from glovity.devices.ft300.driver import FT300Config
    from glovity.devices.glove.link import GloveLinkConfig
    from glovity.devices.rh56.driver import RH56Config

    return {
        "glove": GloveLinkConfig,
        "forearm": ForearmConfig,
        "ft300": FT300Config,
        "rh56": RH56Config,
        "arm": URDriverConfig,
    }


def _settings_of(obj) -> dict:
    keys = ("baud", "servo_ids", "slave_id", "hand_id", "host")
    return {k: getattr(obj, k) for k in keys if getattr(obj, k, None) is not None}


def _with_runtime_loader(path: str) -> tuple[list[Check], dict[str, dict]] | None:
    """The runtime's own rig config loader (runtime/rig_config.py), when this checkout has it: the config is
    valid for doctor exactly when it is valid for `glovity teleop`."""
    try:
        from glovity.runtime.rig_config import load_rig_config
    except ImportError:
        return None
    from glovity.errors import ConfigError

    try:
        cfg = load_rig_config(path)
    except ConfigError as exc:
        return [Check(f"config {path}", False, str(exc), f"edit {path} at the field named", None, "config")], {}
    devices: dict[str, dict] = {}
    for section, role in SECTION_ROLE.items():
        sec = getattr(cfg, section, None)
        if sec is None or role in devices:
            continue
        settings = _settings_of(getattr(sec, "config", None))
        spec = getattr(sec, "port", None)
        settings["port"] = (
            None if spec is None or spec.kind == "auto" else ("twin" if spec.kind == "twin" else spec.value)
        )
        if role == "arm" and settings["port"] == "twin":
            settings["host"] = "twin"
        devices[role] = settings
    summary = cfg.summary() if hasattr(cfg, "summary") else "valid"
    return [Check(f"config {path}", True, f"valid ({summary})", None, None, "config")], devices


def check_config(path: str) -> tuple[list[Check], dict[str, dict]]:
    """The rig config's validity and, per device present, its settings (port, hand_id, baud, host, ...).

    With the runtime's loader (runtime/rig_config.py) the whole file is checked as `glovity teleop` reads
    it; without it each device section goes through its driver's config dataclass (unknown keys, types,
    ranges: the error names the dotted field and the allowed values)."""
    from glovity import config as cfg
    from glovity.errors import ConfigError

    got = _with_runtime_loader(path)
    if got is not None:
        return got
    checks: list[Check] = []
    try:
        data = cfg.load_file(path)
    except ConfigError as exc:
        return [Check(f"config {path}", False, str(exc), "fix the file (TOML)", None, "config")], {}
    classes = _config_classes()
    devices: dict[str, dict] = {}
    for section, role in SECTION_ROLE.items():
        sec = data.get(section)
        if sec is None or role in devices:
            continue
        if not isinstance(sec, dict):
            checks.append(
                Check(
                    f"config [{section}]",
                    False,
                    f"expected a table, got {sec!r}",
                    f"write [{section}] as a table",
                    role,
                    "config",
                )
            )
            continue
        settings = {k: v for k, v in sec.items() if not isinstance(v, dict)}  # sub-tables are the paths' settings
        port = settings.pop("port", None)
        try:
            obj = cfg.from_mapping(classes[role], settings, section)
            if port is not None and (not isinstance(port, str) or not port.strip()):
                raise ConfigError(
                    f'{section}.port: {port!r} is not a port (a path, "usb:VID:PID", a USB serial number, "twin")'
                )
        except ConfigError as exc:
            checks.append(
                Check(f"config [{section}]", False, str(exc), f"edit {path}: the field named", role, "config")
            )
            continue
        devices[role] = {**_settings_of(obj), "port": port}
        checks.append(Check(f"config [{section}]", True, "valid", None, role, "config"))
    if not devices and not checks:
        checks.append(
            Check(
                f"config {path}",
                False,
                f"names no device (sections: {', '.join(sorted(data)) or 'none'})",
                "add a section per device present: [glove], [forearm], [ft300], [hand], [arm]",
                None,
                "config",
            )
        )
    return checks, devices


# -- one serial device -------------------------------------------------------------------------------------------


def _latency_limit(role: str) -> int | None:
    from glovity.devices.forearm.bus import ForearmConfig
    from glovity.devices.ft300.driver import FT300Config

    return {
        "forearm": ForearmConfig().max_latency_timer_ms,
        "ft300": FT300Config().max_latency_timer_ms,
        "rh56": 2,
    }.get(role)


def _from_spec(role: str, spec: str) -> tuple[str | None, str]:
    """A config's port value -> a device path: "usb:VID:PID" (the one port with that id), a USB serial
    number, or a path. Returns (path or None, how it was found or why not)."""
    import re

    from serial.tools import list_ports

    ports = list(list_ports.comports())
    m = re.match(r"^usb:([0-9a-fA-F]{4}):([0-9a-fA-F]{4})$", spec)
    if m:
        vid, pid = int(m.group(1), 16), int(m.group(2), 16)
        found = [p.device for p in ports if p.vid == vid and p.pid == pid]
        if len(found) == 1:
            return found[0], f"by USB id {spec}"
        why = "no port has" if not found else f"{len(found)} ports ({', '.join(found)}) have"
        return None, f"{why} USB id {spec[4:]}"
    if spec.startswith(("/", "./", "../")) or "://" in spec:
        return spec, "given"
    found = [p.device for p in ports if p.serial_number == spec]
    if found:
        return found[0], f"by USB serial number {spec}"
    return None, f"no connected adapter has USB serial number {spec}"


def _resolve(role: str, explicit: str | None) -> tuple[str | None, Check]:
    from glovity.devices import usb
    from glovity.errors import DeviceNotFound

    ids = usb.role_ids()[role]
    if explicit is not None and not explicit.startswith(("/", "./", "../")):
        path, how = _from_spec(role, explicit)
        if path is None:
            return None, Check(f"{role}: found", False, how, _not_found_fix(role), role, "found")
        return path, Check(f"{role} {path}: found", True, f"port {how}", None, role, "found")
    try:
        port = usb.resolve_port(role, explicit, ids, ROLE_DEVICE[role])
    except DeviceNotFound as exc:
        return None, Check(f"{role}: found", False, str(exc).split(". ")[0], _not_found_fix(role), role, "found")
    how = "given" if explicit else "by its saved role or USB id"
    if not os.path.exists(port):
        return None, Check(
            f"{role} {port}: found", False, f"{port} does not exist", _not_found_fix(role), role, "found"
        )
    return port, Check(f"{role} {port}: found", True, f"port {how}", None, role, "found")


def _not_found_fix(role: str) -> str:
    return {
        "glove": "plug the glove in (USB-C) and check `glovity ports`; a new board needs `make flash` and `make deploy`",
        "forearm": "plug the U2D2 in and check `glovity ports`; FTDI adapters look alike: `glovity ports --assign`",
        "ft300": "plug the FT300's USB-RS485 adapter in and check `glovity ports`; then `glovity ports --assign`",
        "rh56": "plug the RH56's USB-RS485 adapter in and check `glovity ports`; then `glovity ports --assign`",
    }[role] + f", or pass --{role}-port PATH"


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
    if port == "twin":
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
    port, found = _resolve(role, port)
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
    roles: dict[str, str | None] = {}
    for role in ("glove", "forearm", "ft300", "rh56"):
        if role in opts.ports:
            roles[role] = opts.ports[role]
        elif role in settings:
            port = settings[role].get("port")
            roles[role] = port if isinstance(port, str) and port else None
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
    if arm_host:
        checks.append(check_arm(str(arm_host)))
    return DoctorReport(checks, inventory)
