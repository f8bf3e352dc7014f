"""The rig config: one TOML file (read with the standard `tomllib`) that names the devices present,
their ports and every parameter. `load_rig_config(path)` checks all of it before anything is
opened: a bad value is one `ConfigError` line naming the dotted key, the value and the allowed
values (exit 2). The sections and their keys are documented in runtime/README.md ("Rig config");
each device section takes its driver's config dataclass fields (so every bound they declare with
`config.bounded` applies), plus `port`.

Ports (`glove.port`, `hand.port`, `ft300.port`, `forearm.port`):

| value | means |
|---|---|
| a path (`/dev/ttyUSB0`, `/dev/serial/by-id/...`) or a pyserial URL (`rfc2217://...`) | that port |
| `"usb:VID:PID"` (hex, e.g. `"usb:303a:4001"`) | the one adapter with these USB ids |
| any other text (e.g. `"FT4TFSC3"`) | the adapter with this USB serial number |
| `"twin"` | the port the `[twin]` announces (its JSON start-up line) |
| left out | the adapter saved for the role by `glovity ports --assign`, else the one VID:PID match |

The arm's `arm.host` is the controller's address, or `"twin"` (the world twin's UR controller on
its 127.0.0.x address); the tracker's `tracker.source` is `"twin"` (the world twin's tracker
channel), `"vive"`, `"survive"`, `"replay"` or `"scripted"`.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from glovity.config import bounded, check_fields, from_mapping, load_file, short_repr
from glovity.errors import ConfigError

SECTIONS = ("rig", "twin", "glove", "hand", "ft300", "forearm", "wrench", "arm", "tracker", "record", "camera")
PATHS = ("hand", "haptics", "wrench", "arm")
# the devices each path needs (config sections)
PATH_DEVICES = {
    "hand": ("glove", "hand"),
    "haptics": ("hand", "glove"),
    "wrench": ("ft300", "forearm"),
    "arm": ("tracker", "arm"),
}
TASKS = ("page-flip", "handover", "pinch", "probe")
OPERATORS = ("none", "page-flip", "handover", "pinch")
PORT_ALLOWED = (
    'allowed: a device path such as /dev/ttyUSB0, "usb:VID:PID" in hex, a USB serial number, "twin", '
    "or leave the key out to use `glovity ports --assign`"
)
USB_RE = re.compile(r"^usb:([0-9a-fA-F]{4}):([0-9a-fA-F]{4})$")
SERIAL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


@dataclass(frozen=True)
class PortSpec:
    """One `port` value, parsed: kind is path, usb, serial, twin or auto."""

    kind: str
    value: str = ""
    vid: int | None = None
    pid: int | None = None

    def __str__(self) -> str:
        return {"auto": "(auto)", "twin": "twin"}.get(self.kind, self.value)


def parse_port(value, where: str) -> PortSpec:
    if value is None:
        return PortSpec("auto")
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{where}: {short_repr(value)} is not a port ({PORT_ALLOWED})")
    v = value.strip()
    if v == "twin":
        return PortSpec("twin", v)
    if v.startswith("usb:"):
        m = USB_RE.match(v)
        if not m:
            raise ConfigError(f'{where}: {v!r} is not a USB id (allowed: "usb:VID:PID" with 4 hex digits each)')
        return PortSpec("usb", v, int(m.group(1), 16), int(m.group(2), 16))
    if v.startswith(("/", "./", "../")) or "://" in v:
        return PortSpec("path", v)
    if SERIAL_RE.match(v):
        return PortSpec("serial", v)
    raise ConfigError(f"{where}: {v!r} is not a port ({PORT_ALLOWED})")


@dataclass
class RigSection:
    name: str = ""
    # paths to run; empty: every path whose devices are in the config
    paths: list[str] = field(default_factory=list)
    # the host's CPU priority while the rig runs (realtime: SCHED_RR, high: nice -10, normal: as started;
    # glovity.priority): every thread of the rig inherits it; refused without CAP_SYS_NICE or the rlimits
    priority: Literal["realtime", "high", "normal"] = "normal"


@dataclass
class TwinSection:
    """The twins to start (present: the rig runs on them). world: `glovity twin world` in its own process
    (the MuJoCo world, the UR, FT300, RH56, glove and forearm twins, the scripted operator); devices: each
    device's own twin in this process (`glovity hand run --twin`, `glovity wrench run --twin`)."""

    kind: Literal["world", "devices"] = "world"
    task: Literal["page-flip", "handover", "pinch", "probe"] = "page-flip"
    seed: int = bounded(2, 0, 1_000_000)
    operator: Literal["none", "page-flip", "handover", "pinch"] = "page-flip"
    feedback: bool = True  # the scripted operator feels the forearm servos and the ERMs
    operator_start: Literal["auto", "manual"] = "auto"
    arm_start: Literal["ready", "home"] = "ready"
    address: str = "auto"  # the UR twin's loopback address; auto: a free 127.0.0.x
    glove_loop_hz: int = bounded(100, 10, 200, "Hz")
    start_timeout_s: float = bounded(60.0, 1.0, 600.0, "s")
    # kind = "world": the twin process's CPU priority (realtime: SCHED_RR, high: nice -10, normal). The twins
    # stand for devices with their own processors: so they keep their device rates while other jobs load
    # the machine (world/README.md, "priority")
    priority: Literal["realtime", "high", "normal"] = "realtime"
    # kind = "devices" only
    glove_motion: str = "demo"  # the glove twin's scripted hand
    hand_object: Literal["none", "cylinder", "card"] = "card"  # what the RH56 twin's fingers close on
    ft_contact: Literal["scripted", "none"] = "scripted"  # the FT300 twin's wrench

    def validate(self) -> None:
        check_fields(self)
        if self.operator != "none" and self.operator != self.task:
            raise ConfigError(
                f"operator: {self.operator!r} needs task = {self.operator!r}, got task {self.task!r} "
                f"(allowed: operator = 'none' or the task's name)"
            )
        if self.address != "auto":
            import ipaddress

            try:
                ip = ipaddress.ip_address(self.address)
            except ValueError:
                ip = None
            if ip is None or ip.version != 4 or not ip.is_loopback:
                raise ConfigError(f"address: {short_repr(self.address)} is not allowed (allowed: 127.0.0.x or auto)")


@dataclass
class FtExtras:
    """[ft300] keys beside the FT300 driver's."""

    # saved: the tare saved for the sensor's serial (`glovity wrench tare`; none saved: no tare, with a
    # warning); rest: the mean reading at rest before the run (bias and the payload's weight, valid while
    # the wrist keeps its orientation); none: the raw wrench; any other text: a tare JSON file
    tare: str = "saved"
    tare_rest_samples: int = bounded(50, 5, 5000)
    # sensor orientation in the arm base frame for the payload compensation when no arm reports it
    orientation_rpy_deg: tuple[float, float, float] = bounded((180.0, 0.0, 0.0), -360.0, 360.0, "deg")

    def validate(self) -> None:
        check_fields(self)
        if self.tare not in ("saved", "rest", "none") and not Path(self.tare).is_file():
            raise ConfigError(
                f"tare: {short_repr(self.tare)} is not a file (allowed: saved, rest, none, or a tare JSON file)"
            )


@dataclass
class WrenchExtras:
    map_file: str | None = None  # a mapping config file (default: the packaged wrench_default.json)


@dataclass
class ArmExtras:
    # saved: `glovity arm calibrate-frame`'s result for the tracker; twin: the world twin's; else a JSON file
    alignment: str = "saved"
    limits: Literal["default", "twin"] = "default"  # twin: the world twin tasks' force stop (40 N, 8 N*m)

    def validate(self) -> None:
        if self.alignment not in ("saved", "twin") and not Path(self.alignment).is_file():
            raise ConfigError(
                f"alignment: {short_repr(self.alignment)} is not a file (allowed: saved, twin, or an alignment JSON "
                "file from `glovity arm calibrate-frame`)"
            )


@dataclass
class TrackerSection:
    source: Literal["twin", "vive", "survive", "replay", "scripted"] = "twin"
    stale_after_s: float = bounded(0.1, 0.005, 2.0, "s")
    serial: str = ""  # vive: the tracker's serial number (LHR-...)
    name: str = ""  # survive: libsurvive's object name (T20); also the alignment's key
    file: str = ""  # replay: the pose stream file
    speed: float = bounded(1.0, 0.05, 20.0)
    loop: bool = False
    zup: bool = False  # convert OpenVR's +Y-up axes to z-up before the alignment
    path: str = ""  # twin: the tracker channel's socket (default: the one the twin announces)
    reconnect_s: float = bounded(0.2, 0.01, 10.0, "s")

    def validate(self) -> None:
        check_fields(self)
        if self.source == "vive" and not self.serial:
            raise ConfigError("serial: required with source = 'vive' (the tracker's serial number, LHR-...)")
        if self.source == "survive" and not self.name:
            raise ConfigError("name: required with source = 'survive' (libsurvive's object name, e.g. T20)")
        if self.source == "replay" and not self.file:
            raise ConfigError("file: required with source = 'replay' (a pose stream file)")

    @property
    def key(self) -> str:
        """The name the tracker's alignment is saved under."""
        return self.serial or self.name or self.source


TWIN_CAMERAS = ("scene", "top", "wrist")


@dataclass
class CameraSection:
    """[camera]: the recorder's camera. kind opencv: device = an index ("0"), /dev/videoN or a video file;
    realsense: device = the serial number ("": the only one connected); twin: device = the world twin's
    camera ("scene", default; "top", "wrist"), rendered by its renderer process at fps; none: no camera."""

    kind: Literal["opencv", "realsense", "twin", "none"] = "none"
    device: str = ""
    width: int = bounded(640, 16, 1920, "px")
    height: int = bounded(480, 16, 1080, "px")
    fps: float = bounded(30.0, 1.0, 120.0, "fps")

    def validate(self) -> None:
        check_fields(self)
        if self.kind == "twin":
            if self.device not in ("", *TWIN_CAMERAS):
                raise ConfigError(
                    f"device: {short_repr(self.device)} is not a world twin camera (allowed: {', '.join(TWIN_CAMERAS)})"
                )
            if self.fps > 60.0:
                raise ConfigError(f"fps: {self.fps:g} is out of range for kind = 'twin' (allowed: 1..60 fps)")

    @property
    def twin_camera(self) -> str:
        return self.device or "scene"

    def spec(self, twin_info: dict | None = None) -> dict | None:
        """The camera spec for `Recorder.stream(name, schema.camera(height, width, fps), source=spec)`
        (record.cameras.camera_from_spec); None for kind none. twin: the ring named by the twin's start-up line."""
        size = {"width": self.width, "height": self.height, "fps": self.fps}
        if self.kind == "none":
            return None
        if self.kind == "opencv":
            dev = self.device or "0"
            return {"kind": "opencv", "source": int(dev) if dev.isdigit() else dev, **size}
        if self.kind == "realsense":
            return {"kind": "realsense", "serial": self.device or None, **size}
        cams = (((twin_info or {}).get("channels") or {}).get("camera") or {}).get("cameras") or {}
        if self.twin_camera not in cams:
            raise ConfigError(
                f"camera.device: the world twin renders no {self.twin_camera!r} camera (it renders: "
                f"{', '.join(cams) or 'none'}); start it with --camera {self.twin_camera}"
            )
        return {"kind": "twin", "shm": cams[self.twin_camera]["shm"], **size}


@dataclass
class RecordSection:
    """`glovity record`: the resampled table (`table_steps` in `table_s`: the paper's 150 steps in 13 s), the
    task's contact threshold (the `no_contact` gate) and the default episode length."""

    table_steps: int = bounded(150, 2, 1_000_000)
    table_s: float = bounded(13.0, 0.1, 86400.0, "s")
    episode_s: float = bounded(13.0, 0.5, 86400.0, "s")
    contact_threshold_n: float = bounded(2.0, 0.0, 1000.0, "N")

    def validate(self) -> None:
        check_fields(self)
        rate = self.table_steps / self.table_s
        if not 0.1 <= rate <= 1000.0:
            raise ConfigError(
                f"table_steps: {self.table_steps} in {self.table_s} s is {rate:g} Hz (allowed: 0.1..1000 Hz)"
            )

    @property
    def table_rate_hz(self) -> float:
        return self.table_steps / self.table_s


@dataclass
class DeviceSection:
    """A device section: its port, its driver's config, and the sub-tables/extras it takes."""

    port: PortSpec
    config: object
    extras: object | None = None


@dataclass
class RigConfig:
    source: str = ""
    rig: RigSection = field(default_factory=RigSection)
    twin: TwinSection | None = None
    glove: DeviceSection | None = None
    hand: DeviceSection | None = None  # config: RH56Config; extras: HandPathConfig ([hand.path])
    ft300: DeviceSection | None = None  # config: FT300Config; extras: FtExtras
    forearm: DeviceSection | None = None  # config: ForearmConfig
    wrench: object | None = None  # (WrenchPathConfig, WrenchMapConfig) when [wrench] or the path runs
    arm: DeviceSection | None = (
        None  # config: URDriverConfig ("twin" host: port.kind twin); extras (ArmPathConfig, ArmExtras)
    )
    tracker: TrackerSection | None = None
    record: RecordSection = field(default_factory=RecordSection)  # `glovity record` only
    camera: CameraSection | None = None  # [camera] with kind other than "none"
    paths: tuple[str, ...] = ()

    def devices(self) -> list[str]:
        return [n for n in ("glove", "hand", "ft300", "forearm", "arm", "tracker") if getattr(self, n) is not None]

    def twin_devices(self) -> list[str]:
        """The devices whose port is the twin's (in the world twin's --devices names)."""
        out = []
        for sec, twin_name in (("glove", "glove"), ("hand", "rh56"), ("ft300", "ft300"), ("forearm", "forearm")):
            s = getattr(self, sec)
            if s is not None and s.port.kind == "twin":
                out.append(twin_name)
        if self.arm is not None and self.arm.port.kind == "twin":
            out.append("ur")
        return out

    def summary(self) -> str:
        twin = f"twin {self.twin.kind}" if self.twin is not None else "hardware"
        return f"{self.rig.name or Path(self.source).stem or 'rig'}: paths {', '.join(self.paths)} on {twin}"


# -- loading ----------------------------------------------------------------------------------------


def _fix(msg: str, where: str) -> str:
    """Collapse the prefixes that a config's own validate() adds to from_mapping's (arm.arm.x, arm.path.arm_path.x)."""
    for own in ("arm.", "arm_path.", "glove.", "tracker."):
        msg = msg.replace(f"{where}.{own}", f"{where}.")
    return msg.replace(f"{where}.{where}.", f"{where}.")


def _build(cls, data: dict, where: str):
    try:
        return from_mapping(cls, data, where)
    except ConfigError as exc:
        raise ConfigError(_fix(str(exc), where)) from None


def _split(data, where: str, main_cls, extra_cls=None, subtables: dict | None = None, has_port: bool = True):
    """(port, main config, extras config, {subtable: config}) from one section; unknown keys name every
    valid one. A subtable whose class is None is returned as its dict (checked by the caller)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table ([{where}]), got {short_repr(data)}")
    subtables = subtables or {}
    main_fields = {f.name for f in dataclasses.fields(main_cls) if f.init}
    extra_fields = {f.name for f in dataclasses.fields(extra_cls) if f.init} if extra_cls else set()
    valid = main_fields | extra_fields | set(subtables) | ({"port"} if has_port else set())
    unknown = sorted(set(data) - valid)
    if unknown:
        raise ConfigError(f"unknown config field {where}.{unknown[0]} (valid fields: {', '.join(sorted(valid))})")
    d = dict(data)
    port = parse_port(d.pop("port", None), f"{where}.port") if has_port else None
    subs = {}
    for name, cls in subtables.items():
        sub = d.pop(name, {})
        if not isinstance(sub, dict):
            raise ConfigError(f"{where}.{name}: expected a table ([{where}.{name}]), got {short_repr(sub)}")
        subs[name] = sub if cls is None else _build(cls, sub, f"{where}.{name}")
    extras = _build(extra_cls, {k: d.pop(k) for k in list(d) if k in extra_fields}, where) if extra_cls else None
    main = _build(main_cls, {**d, **({"port": None} if "port" in main_fields else {})}, where)
    return port, main, extras, subs


def rig_config_from_mapping(data: dict, source: str = "") -> RigConfig:
    """Every section checked; the paths to run decided (see the module docstring)."""
    from glovity.devices.arm.driver import URDriverConfig
    from glovity.devices.forearm.bus import ForearmConfig
    from glovity.devices.ft300.driver import FT300Config
    from glovity.devices.glove.link import GloveLinkConfig
    from glovity.devices.rh56.driver import RH56Config
    from glovity.paths.arm import ArmPathConfig
    from glovity.paths.hand_path import HandPathConfig
    from glovity.paths.wrench_path import WrenchPathConfig

    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"unknown config section [{unknown[0]}] (valid sections: {', '.join(SECTIONS)})")
    cfg = RigConfig(source=source)
    cfg.rig = _build(RigSection, data.get("rig", {}) if isinstance(data.get("rig", {}), dict) else None, "rig")
    for p in cfg.rig.paths:
        if p not in PATHS:
            raise ConfigError(f"rig.paths: {short_repr(p)} is not a path (allowed: {', '.join(PATHS)})")
    if "twin" in data:
        cfg.twin = _build(TwinSection, data["twin"], "twin")
    if "glove" in data:
        port, main, _, _ = _split(data["glove"], "glove", GloveLinkConfig)
        cfg.glove = DeviceSection(port, main)
    if "hand" in data:
        port, main, _, subs = _split(data["hand"], "hand", RH56Config, subtables={"path": HandPathConfig})
        cfg.hand = DeviceSection(port, main, subs["path"])
    if "ft300" in data:
        port, main, extras, _ = _split(data["ft300"], "ft300", FT300Config, FtExtras)
        cfg.ft300 = DeviceSection(port, main, extras)
    if "forearm" in data:
        port, main, _, _ = _split(data["forearm"], "forearm", ForearmConfig)
        cfg.forearm = DeviceSection(port, main)
    _, wpath, wextra, wsubs = _split(
        data.get("wrench", {}), "wrench", WrenchPathConfig, WrenchExtras, {"map": None}, has_port=False
    )
    cfg.wrench = (wpath, _map_config(wextra, wsubs["map"]))
    if "arm" in data:
        arm_data = data["arm"]
        if not isinstance(arm_data, dict):
            raise ConfigError(f"arm: expected a table ([arm]), got {short_repr(arm_data)}")
        host = arm_data.get("host", "127.0.0.1")
        twin_host = host == "twin"
        _, main, extras, subs = _split(
            {**arm_data, "host": "127.0.0.1" if twin_host else host},
            "arm",
            URDriverConfig,
            ArmExtras,
            {"path": ArmPathConfig},
            has_port=False,
        )
        apath = subs["path"]
        path_tcp = (arm_data.get("path") or {}).get("tcp_offset") if isinstance(arm_data.get("path"), dict) else None
        if path_tcp is None:
            apath = dataclasses.replace(apath, tcp_offset=tuple(main.tcp_offset))
        elif tuple(float(v) for v in path_tcp) != tuple(main.tcp_offset):
            raise ConfigError(
                f"arm.path.tcp_offset: {list(path_tcp)} differs from arm.tcp_offset {list(main.tcp_offset)} "
                "(allowed: the same TCP for the driver and the path; set arm.tcp_offset only)"
            )
        cfg.arm = DeviceSection(PortSpec("twin" if twin_host else "path", host), main, (apath, extras))
    if "tracker" in data:
        cfg.tracker = _build(TrackerSection, data["tracker"], "tracker")
    if "record" in data:
        rec = data["record"]
        if not isinstance(rec, dict):
            raise ConfigError(f"record: expected a table ([record]), got {short_repr(rec)}")
        cfg.record = _build(RecordSection, rec, "record")
    if "camera" in data:
        cam = _build(CameraSection, data["camera"], "camera")
        if cam.kind == "twin" and (cfg.twin is None or cfg.twin.kind != "world"):
            raise ConfigError('camera.kind: "twin" needs a [twin] section with kind = "world" (its renderer)')
        cfg.camera = cam if cam.kind != "none" else None
    _check_twin_ports(cfg)
    cfg.paths = _decide_paths(cfg)
    return cfg


def _map_config(extras: WrenchExtras, table: dict):
    """The wrench mapping: the packaged default (or map_file) with [wrench.map] on top."""
    from glovity.paths.wrench_map import WrenchMapConfig, default_config_path

    base = {}
    p = Path(extras.map_file) if extras.map_file else default_config_path()
    if extras.map_file or p.exists():
        try:
            base = load_file(p)
        except ConfigError as exc:
            raise ConfigError(f"wrench.map_file: {exc}") from None
    if not isinstance(table, dict):
        raise ConfigError(f"wrench.map: expected a table ([wrench.map]), got {short_repr(table)}")
    merged = {**base, **table}
    if isinstance(base.get("filter"), dict) and isinstance(table.get("filter"), dict):
        merged["filter"] = {**base["filter"], **table["filter"]}
    return _build(WrenchMapConfig, merged, "wrench.map")


def _check_twin_ports(cfg: RigConfig) -> None:
    twin = cfg.twin
    for sec in ("glove", "hand", "ft300", "forearm", "arm"):
        s = getattr(cfg, sec)
        if s is None or s.port.kind != "twin":
            continue
        key = "arm.host" if sec == "arm" else f"{sec}.port"
        if twin is None:
            raise ConfigError(f'{key}: "twin" needs a [twin] section (allowed: a real port, or add [twin])')
        if sec == "arm" and twin.kind != "world":
            raise ConfigError(f'{key}: "twin" needs twin.kind = "world" (the UR twin runs on the MuJoCo world)')
    if cfg.arm is not None and cfg.arm.extras[1].alignment == "twin" and (twin is None or twin.kind != "world"):
        raise ConfigError('arm.alignment: "twin" needs a [twin] section with kind = "world"')
    if cfg.tracker is not None and cfg.tracker.source == "twin":
        if twin is None or twin.kind != "world":
            raise ConfigError('tracker.source: "twin" needs a [twin] section with kind = "world" (its tracker channel)')
    if twin is not None and twin.kind == "world" and twin.operator != "none":
        need = {"glove": cfg.glove, "tracker": cfg.tracker}
        missing = [n for n, s in need.items() if s is None]
        if missing:
            raise ConfigError(
                f"twin.operator: the scripted operator acts through the glove and the tracker, but the config has "
                f"no [{missing[0]}] (allowed: add it, or operator = 'none')"
            )
    if twin is not None and not cfg.twin_devices() and not (cfg.tracker and cfg.tracker.source == "twin"):
        raise ConfigError('twin: no device uses the twin (set a port, or arm.host, to "twin"; or remove [twin])')


def _decide_paths(cfg: RigConfig) -> tuple[str, ...]:
    present = {n for n in ("glove", "hand", "ft300", "forearm", "arm", "tracker") if getattr(cfg, n) is not None}
    if not present:
        raise ConfigError("the config names no device (allowed sections: glove, hand, ft300, forearm, arm, tracker)")
    if cfg.rig.paths:
        for p in cfg.rig.paths:
            missing = [d for d in PATH_DEVICES[p] if d not in present]
            if missing:
                raise ConfigError(
                    f"rig.paths: the {p} path needs [{'] and ['.join(PATH_DEVICES[p])}], but the config has no "
                    f"[{missing[0]}] (allowed: add it, or leave {p!r} out of rig.paths)"
                )
        paths = tuple(p for p in PATHS if p in cfg.rig.paths)
    else:
        paths = tuple(p for p in PATHS if all(d in present for d in PATH_DEVICES[p]))
    if not paths:
        have = ", ".join(sorted(present))
        raise ConfigError(
            f"the config's devices ({have}) make no path (a path needs: hand = glove + hand, wrench = ft300 + "
            "forearm, arm = tracker + arm)"
        )
    used = {d for p in paths for d in PATH_DEVICES[p]}
    if "arm" in paths and "ft300" in present:
        used.add("ft300")  # the arm's force stop
    idle = sorted(present - used)
    if idle:
        raise ConfigError(f"[{idle[0]}]: no path in rig.paths uses this device (allowed: remove it, or add its path)")
    return paths


MAX_EXTENDS = 8


def _merge(base: dict, over: dict) -> dict:
    """`over` on top of `base`: tables merge key by key, any other value replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _load_with_extends(p: Path, chain: tuple[Path, ...] = ()) -> dict:
    """The file's tables on top of those of the file its top-level `extends` names (a path relative to
    this file; extends may chain): a rig variant states only what differs from its base."""
    data = load_file(p)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base.endswith(".toml"):
        raise ConfigError(f"{p}: extends: {base!r} is not a .toml file name (a path relative to {p.parent})")
    bp = (p.parent / base).resolve()
    if bp in chain or len(chain) >= MAX_EXTENDS:
        raise ConfigError(f"{p}: extends: {base!r} makes a loop (" + " -> ".join(str(c) for c in (*chain, bp)) + ")")
    if not bp.is_file():
        raise ConfigError(f"{p}: extends: {bp} does not exist")
    return _merge(_load_with_extends(bp, (*chain, bp)), data)


def load_rig_config(path: str | Path) -> RigConfig:
    """A rig config file (TOML), checked entirely; errors name the file and the dotted key. A top-level
    `extends = "base.toml"` starts from that file (configs/sim-camera.toml: sim.toml plus a camera)."""
    p = Path(path)
    if p.suffix != ".toml":
        raise ConfigError(f"--config: {p} is not a .toml file (a rig config is TOML)")
    data = _load_with_extends(p, (p.resolve(),))
    try:
        return rig_config_from_mapping(data, str(p))
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def default_config_path() -> Path:
    """configs/sim.toml (packaged: glovity/data/configs/sim.toml)."""
    return Path(__file__).resolve().parent.parent / "data" / "configs" / "sim.toml"


def shipped_configs() -> list[Path]:
    return sorted((Path(__file__).resolve().parent.parent / "data" / "configs").glob("*.toml"))
