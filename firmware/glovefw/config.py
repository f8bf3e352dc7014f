# Glove configuration: DEFAULTS (defaults.py) merged with /config.json,
# dotted-key get/set with validation, crash-safe save. Runs outside the hot
# loop (floats and allocation are fine here).
#
# A value is accepted only if the loop can hold what it derives from it: its
# type, its range (RANGES), the rules between keys (validate) and then a trial
# build of everything the loop derives from the config (glovefw.derive.check:
# it must not raise and must yield small ints only). So a value such as
# fusion.bias_time_constant_s=1e-320, inside its range but overflowing the
# derived gain, is refused with a result code instead of crashing the loop.
#
# Files: a bad key in /config.json costs only that key (the others, Hall
# calibration included, are kept, and each bad key is reported); save() writes
# a temporary file and renames it over the old one, and load() finishes or
# undoes a save a power cut interrupted, so the file is always the old or the
# new one. A saved config that still fails at boot is set aside
# (/config.json.bad) by main.py, never a boot loop.
import json

from glovefw import wire
from glovefw.defaults import DEFAULTS

MAX_FILE_BYTES = 16384  # several times DEFAULTS; a larger file is not a config
MAX_LOG_KEYS = 6  # bad keys reported one LOG line each, then a count

# GPIOs a config may use on the ESP32-S3: not 0 (BOOT strap, read at start-up),
# 19/20 (USB D-/D+: the link itself), 26..37 (SPI flash and octal PSRAM),
# 45/46 (strapping). Hall needs an ADC1 channel (GPIO1..10).
_GPIO_OK = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 21, 38, 39, 40, 41, 42, 43, 44, 47, 48)
_ADC1 = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10)

# (min, max) per dotted key; "*" matches any list index. A key without a row
# only needs its type (strings: printable ASCII, at most 32 characters).
RANGES = {
    "version": (1, 1),
    "loop_hz": (10, 200),
    "pins.*.gpio": (1, 48),
    "i2c.freq_hz": (10000, 1000000),
    "i2c.timeout_us": (100, 100000),
    "imus.*.bus": (0, 1),
    "imus.*.addr": (0x08, 0x77),
    "erm.pwm_freq_hz": (10, 40000),
    "erm.gain.*": (0.0, 4.0),
    "erm.watchdog_ms": (20, 10000),
    "erm.max_total_duty": (0.0, 5.0),
    "fusion.time_constant_s": (0.02, 100.0),
    "fusion.startup_s": (0.0, 10.0),
    "fusion.startup_time_constant_s": (0.02, 100.0),
    "fusion.imu_distance_m.*": (0.0, 0.1),
    "fusion.imu_height_m.*": (0.0, 0.1),
    "fusion.acc_mag_tol_low_g": (0.0, 2.0),
    "fusion.acc_mag_tol_high_g": (0.001, 4.0),
    "fusion.rate_low_dps": (0.0, 2000.0),
    "fusion.rate_high_dps": (0.1, 4000.0),
    "fusion.hand_rate_low_dps": (0.0, 2000.0),
    "fusion.hand_rate_high_dps": (0.1, 4000.0),
    "fusion.hand_accel_low_dps2": (0.0, 20000.0),
    "fusion.hand_accel_high_dps2": (1.0, 40000.0),
    "fusion.rate_accel_low_dps2": (0.0, 20000.0),
    "fusion.rate_accel_high_dps2": (1.0, 40000.0),
    "fusion.proj_low_g": (0.0, 1.0),
    "fusion.proj_high_g": (0.01, 1.0),
    "fusion.gyro_deadband_dps": (0.0, 20.0),
    "fusion.bias_time_constant_s": (0.0, 1000.0),
    "fusion.acc_bias_time_constant_s": (0.0, 1000.0),
    "fusion.acc_bias_rate_dps": (0.0, 2000.0),
    "fusion.acc_bias_accel_dps2": (0.0, 40000.0),
    "fusion.acc_weight_floor": (0.0, 1.0),
    "fusion.rot_proj_low_g": (0.0, 1.0),
    "fusion.rot_proj_high_g": (0.01, 1.0),
    "fusion.pinch_rot_deg": (-90.0, 90.0),
    "fusion.pinch_anchor_s": (0.0, 100.0),
    "fusion.pinch_bias_gain": (0.0, 1.0),
    "fusion.flat_bend_deg": (0.0, 45.0),
    "fusion.rot_drift_dps": (0.0, 20.0),
    "fusion.pinch_rot_tol_deg": (0.0, 90.0),
    "fusion.rest_s": (0.0, 10.0),
    "fusion.rest_gyro_span_dps": (0.0, 50.0),
    "fusion.rest_acc_span_g": (0.0, 1.0),
    "fusion.rest_bias_max_dps": (0.0, 100.0),
    "fusion.moving_average_s": (0.0, 0.3),
    "fusion.thumb_rot_limit_deg": (1.0, 170.0),
    "fusion.zero_s": (0.01, 2.5),
    "fusion.imu_retry_loops": (1, 10000),
    "hall.h_low_uv": (0, 3600000),
    "hall.h_high_uv": (0, 3600000),
    "hall.lowpass_beta": (0.001, 1.0),
    "hall.oversample": (1, 64),
    "hall.min_uv": (0, 3600000),
    "hall.max_uv": (0, 3600000),
    # the capture sums cal_samples readings of up to 3.6 V in uV: 256 keep it a small int
    "hall.cal_samples": (1, 256),
    "hall.cal_low_frac": (0.0, 1.0),
    "hall.cal_high_frac": (0.0, 1.0),
    "hall.cal_min_span_uv": (1000, 3600000),
}
READ_ONLY = ("version",)
# (high, low) pairs whose derived ramps need high > low
_PAIRS = (
    ("fusion.acc_mag_tol_high_g", "fusion.acc_mag_tol_low_g"),
    ("fusion.rate_high_dps", "fusion.rate_low_dps"),
    ("fusion.hand_rate_high_dps", "fusion.hand_rate_low_dps"),
    ("fusion.hand_accel_high_dps2", "fusion.hand_accel_low_dps2"),
    ("fusion.rate_accel_high_dps2", "fusion.rate_accel_low_dps2"),
    ("fusion.proj_high_g", "fusion.proj_low_g"),
    ("fusion.rot_proj_high_g", "fusion.rot_proj_low_g"),
    ("hall.max_uv", "hall.min_uv"),
)
# The user's Hall calibration: kept whenever the rest of a saved config is dropped.
HALL_CAL_KEYS = ("hall.h_low_uv", "hall.h_high_uv", "fusion.pinch_rot_deg")  # CALIBRATE step 3 sets all three


class ConfigError(ValueError):
    def __init__(self, code, msg):
        super().__init__(msg)
        self.code = code
        self.msg = msg


def deep_copy(v):
    """Copy of a config tree (only ever called on trees shaped like DEFAULTS); scalars are shared."""
    if isinstance(v, dict):
        return {k: (deep_copy(x) if isinstance(x, (dict, list)) else x) for k, x in v.items()}
    if isinstance(v, list):
        return [(deep_copy(x) if isinstance(x, (dict, list)) else x) for x in v]
    return v


_WILD = []  # (pattern parts, range) of the RANGES keys with a "*", built on first use


def _range_for(path):
    rng = RANGES.get(path)
    if rng is not None:
        return rng
    if not _WILD:
        for pat, r in RANGES.items():
            if "*" in pat:
                _WILD.append((pat.split("."), r))
    parts = path.split(".")
    for pp, r in _WILD:
        if len(pp) != len(parts):
            continue
        ok = True
        for a, b in zip(pp, parts):
            if a != "*" and a != b:
                ok = False
                break
        if ok:
            return r
    return None


def _short(v):
    """repr() of a value, cut short: a crafted value must not flood a reply or a LOG line."""
    try:
        r = repr(v) if isinstance(v, (int, float, bool, str)) or v is None else type(v).__name__
    except Exception:
        r = "?"
    return r if len(r) <= 24 else r[:21] + "..."


def _check_leaf(ref, v, path):
    """Type and range of one value against the DEFAULTS value `ref`; returns the value to store.

    Never recurses into `v` (a hostile file may nest deeply): containers are
    only accepted where DEFAULTS has one, and walked by DEFAULTS' shape.
    """
    if isinstance(ref, bool):
        if not isinstance(v, bool):
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": expected true/false")
        return v
    if isinstance(ref, str):
        if not isinstance(v, str) or len(v) > 32:
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": expected a string of at most 32 characters")
        for ch in v:
            if not " " <= ch <= "~":  # VERSION carries it as one byte per character
                raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": printable ASCII only")
        return v
    if isinstance(ref, int):
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": expected an integer, got " + _short(v))
    elif isinstance(ref, float):
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": expected a number, got " + _short(v))
    else:
        raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": unsupported value")
    rng = _range_for(path)
    # "not (lo <= v <= hi)" also refuses NaN; the range comes before float(), so a huge int cannot overflow it
    if rng is not None and not (rng[0] <= v <= rng[1]):
        raise ConfigError(wire.RESULT_BAD_ARGUMENT, "%s: %s outside %r..%r" % (path, _short(v), rng[0], rng[1]))
    if isinstance(ref, float):
        v = float(v)
        if v != v or v in (float("inf"), float("-inf")):
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": must be a finite number")
    return v


def _check_tree(ref, v, path):
    """A whole subtree (CONFIG_SET of e.g. "erm" or "imus.2"); returns the checked copy."""
    if isinstance(ref, dict):
        if not isinstance(v, dict):
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + ": expected an object")
        for k in v:
            if k not in ref:
                raise ConfigError(wire.RESULT_UNKNOWN_KEY, path + "." + str(k) + ": unknown key")
        out = {}
        for k in ref:
            if k not in v:
                raise ConfigError(wire.RESULT_BAD_ARGUMENT, path + "." + k + ": missing")
            out[k] = _check_tree(ref[k], v[k], path + "." + k)
        return out
    if isinstance(ref, list):
        if not isinstance(v, list) or len(v) != len(ref):
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, "%s: expected a list of %d" % (path, len(ref)))
        return [_check_tree(ref[i], v[i], path + "." + str(i)) for i in range(len(ref))]
    return _check_leaf(ref, v, path)


def _get(cfg, dotted):
    node = cfg
    for p in dotted.split("."):
        node = node[int(p)] if isinstance(node, list) else node[p]
    return node


def validate(cfg):
    """Rules between keys of a complete config (each value already checked). Raises ConfigError."""
    bad = wire.RESULT_BAD_ARGUMENT
    seen = []
    for i, imu in enumerate(cfg["imus"]):
        if imu["name"] != wire.IMU_NAMES[i]:
            raise ConfigError(bad, "imus.%d.name: must be %s" % (i, wire.IMU_NAMES[i]))
        key = (imu["bus"], imu["addr"])
        if key in seen:
            raise ConfigError(bad, "imus.%d: bus %d address 0x%02x is used twice" % (i, key[0], key[1]))
        seen.append(key)
    for hi, lo in _PAIRS:
        if _get(cfg, hi) <= _get(cfg, lo):
            raise ConfigError(bad, "%s must exceed %s" % (hi, lo))
    ti = cfg["fusion"]["bias_time_constant_s"]
    if 0 < ti < 1.0:
        raise ConfigError(bad, "fusion.bias_time_constant_s: %r, must be 0 (off) or 1..1000 s" % ti)
    h = cfg["hall"]
    if h["h_low_uv"] == h["h_high_uv"]:
        raise ConfigError(bad, "hall.h_low_uv and hall.h_high_uv must differ")
    gpios = []
    for name, p in cfg["pins"].items():
        g = p["gpio"]
        if g not in _GPIO_OK:
            raise ConfigError(
                bad, "pins.%s.gpio: GPIO %d is reserved on the ESP32-S3 (boot, USB, flash/PSRAM)" % (name, g)
            )
        if g in gpios:
            raise ConfigError(bad, "pins: GPIO %d is assigned twice" % g)
        gpios.append(g)
    if cfg["pins"]["hall"]["gpio"] not in _ADC1:
        raise ConfigError(bad, "pins.hall.gpio: the Hall sensor needs an ADC1 pin (GPIO1..10)")
    return cfg


def check(cfg):
    """validate() and the trial build of what the loop derives from cfg (glovefw.derive)."""
    validate(cfg)
    from glovefw import derive  # late: derive builds the loop's objects, which import this module

    derive.check(cfg)
    return cfg


def _index(p):
    """A list index written in ASCII digits (at most 3), else -1. (str.isdigit() also accepts
    digits such as '\u00b9' that int() refuses: the fuzzing benchmark found that one.)"""
    if not 0 < len(p) < 4:
        return -1
    for ch in p:
        if not "0" <= ch <= "9":
            return -1
    return int(p)


def _walk(cfg, key):
    """(container, index) of a dotted key; raises ConfigError(UNKNOWN_KEY)."""
    parts = key.split(".")
    node = cfg
    for i, p in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, dict):
            if p not in node:
                break
            if last:
                return node, p
            node = node[p]
        elif isinstance(node, list):
            j = _index(p)
            if not 0 <= j < len(node):
                break
            if last:
                return node, j
            node = node[j]
        else:
            break
    raise ConfigError(wire.RESULT_UNKNOWN_KEY, "unknown key " + key[:64])


def _leaves(ref, saved, path, out, errors):
    """(container, index, dotted key, saved value) of every leaf of a saved tree, walked along `ref`
    (a tree shaped like DEFAULTS; container[index] is the leaf's place in it). Unknown keys and
    wrong shapes go to `errors`. Recursion depth is that of DEFAULTS, whatever the file holds."""
    if isinstance(ref, dict):
        if not isinstance(saved, dict):
            errors.append((path or "config", "expected an object"))
            return
        for k, v in saved.items():
            key = path + "." + str(k) if path else str(k)
            if k not in ref:
                errors.append((key[:64], "unknown key"))
            elif isinstance(ref[k], (dict, list)):
                _leaves(ref[k], v, key, out, errors)
            else:
                out.append((ref, k, key, v))
    else:  # a list
        if not isinstance(saved, list) or len(saved) != len(ref):
            errors.append((path, "expected a list of %d" % len(ref)))
            return
        for i in range(len(ref)):
            key = path + "." + str(i)
            if isinstance(ref[i], (dict, list)):
                _leaves(ref[i], saved[i], key, out, errors)
            else:
                out.append((ref, i, key, saved[i]))


class _Fs:
    """The filesystem calls Config makes (tests inject a fake that cuts power mid-save)."""

    def open(self, path, mode):
        return open(path, mode)

    def rename(self, a, b):
        import os

        os.rename(a, b)

    def remove(self, path):
        import os

        os.remove(path)

    def size(self, path):
        """Bytes in the file, or -1 if it does not exist."""
        import os

        try:
            return os.stat(path)[6]
        except OSError:
            return -1


class Config:
    def __init__(self, path="/config.json", fs=None):
        self.path = path
        self.fs = fs or _Fs()
        self.data = deep_copy(DEFAULTS)
        self.load_errors = []  # LOG lines about the saved file (boot sends them)
        self.from_file = False  # data holds values read from the saved file
        self._boot_pending = False

    @property
    def load_error(self):
        return "; ".join(self.load_errors) if self.load_errors else None

    def _note(self, text):
        self.load_errors.append(text[:200])

    # -- loading -------------------------------------------------------------
    def _quietly(self, fn, *args):
        try:
            fn(*args)
            return True
        except OSError:
            return False

    def _read_json(self, path):
        """The parsed file, or None if absent; raises ValueError naming the problem."""
        fs = self.fs
        n = fs.size(path)
        if n < 0:
            return None
        if n > MAX_FILE_BYTES:
            raise ValueError("%d bytes, more than a config (%d)" % (n, MAX_FILE_BYTES))
        try:
            with fs.open(path, "rb") as f:
                raw = f.read(MAX_FILE_BYTES + 1)
            return json.loads(raw.decode())
        except OSError:
            raise
        except Exception as e:  # UnicodeError, ValueError, and recursion (RuntimeError on MicroPython)
            raise ValueError("not valid JSON (%s)" % type(e).__name__)

    def recover(self):
        """Finish or undo a save that a power cut interrupted (see save())."""
        p = self.path
        tmp = p + ".tmp"
        old = p + ".old"
        fs = self.fs
        if fs.size(p) >= 0:
            # the committed file exists: a leftover tmp is an unfinished (or unused) new one
            self._quietly(fs.remove, tmp)
            self._quietly(fs.remove, old)
            return
        try:
            complete = isinstance(self._read_json(tmp), dict)
        except (OSError, ValueError):
            complete = False
        if complete:
            fs.rename(tmp, p)  # it was fully written before the old file was moved aside
            self._quietly(fs.remove, old)
        else:
            self._quietly(fs.remove, tmp)
            if fs.size(old) >= 0:
                fs.rename(old, p)

    def load(self):
        """Merge the saved file over DEFAULTS, key by key; returns True if any saved value is in use.

        Never raises on the file's contents: an unreadable file leaves DEFAULTS;
        each bad key is dropped and reported in load_errors, the rest are kept.
        """
        self.load_errors = []
        try:
            self.recover()
            saved = self._read_json(self.path)
        except (OSError, ValueError) as e:
            self._note("config file %s unusable (%s); using defaults" % (self.path, e))
            return False
        if saved is None:
            return False
        pairs = []
        errors = []
        cand = deep_copy(DEFAULTS)
        _leaves(cand, saved, "", pairs, errors)
        try:
            if errors:
                raise ConfigError(wire.RESULT_UNKNOWN_KEY, "")
            for c, i, key, v in pairs:  # fast path: the whole file at once
                c[i] = _check_leaf(c[i], v, key)
            check(cand)
            self.data = cand
        except ConfigError:
            self.data = self._merge_key_by_key(saved, errors)
        except Exception as e:  # a derive bug must not stop the glove from booting
            errors.append(("config", type(e).__name__))
            self.data = self._merge_key_by_key(saved, errors)
        self.from_file = self.data != DEFAULTS
        for key, why in errors[:MAX_LOG_KEYS]:
            self._note("config file %s: %s: %s; key ignored, the other keys kept" % (self.path, key, why))
        if len(errors) > MAX_LOG_KEYS:
            self._note("config file %s: %d more bad keys ignored" % (self.path, len(errors) - MAX_LOG_KEYS))
        return self.from_file

    def _merge_key_by_key(self, saved, errors):
        """Keep every saved value that DEFAULTS plus the values kept so far accept.

        Passes repeat while one succeeds, so a pair rule (high > low) whose two
        keys changed together is met whatever their order in the file.
        """
        data = deep_copy(DEFAULTS)
        pairs = []
        _leaves(data, saved, "", pairs, [])  # the shape errors are in `errors` already
        todo = []
        why = {}
        for c, i, key, v in pairs:  # a value equal to the default changes nothing; a bad type or range: no trial
            try:
                if _check_leaf(c[i], v, key) == c[i]:
                    continue
                todo.append((key, v))
            except ConfigError as e:
                errors.append((key, e.msg))
        progress = True
        while todo and progress:
            progress = False
            left = []
            for key, v in todo:
                try:
                    self._set_checked(data, key, v)
                    progress = True
                except ConfigError as e:
                    why[key] = e.msg
                    left.append((key, v))
                except Exception as e:
                    why[key] = type(e).__name__
                    left.append((key, v))
            todo = left
        for key, _ in todo:
            errors.append((key, why.get(key, "refused")))
        return data

    def _set_checked(self, data, key, value):
        """Set `key` to `value` in `data` if the result passes check(); else `data` is left as it was
        and ConfigError raised. (In place: no copy of the whole config per key.)"""
        c, i = _walk(data, key)
        new = _check_tree(c[i], value, key)
        old = c[i]
        c[i] = new
        try:
            check(data)
        except ConfigError as e:
            c[i] = old
            if e.msg.startswith(key):
                raise
            raise ConfigError(e.code, key + "=" + _short(value) + " refused: " + e.msg)
        except BaseException:
            c[i] = old
            raise

    def reset_to_defaults(self, keep=HALL_CAL_KEYS):
        """DEFAULTS plus the `keep` keys of the current data where DEFAULTS accepts them."""
        data = deep_copy(DEFAULTS)
        for key in keep:
            try:
                c, i = _walk(self.data, key)
                self._set_checked(data, key, c[i])
            except ConfigError:
                pass  # a kept key that DEFAULTS refuses is dropped (documented); any other error is a bug: raised
        self.data = data
        self.from_file = False

    def set_aside(self, why):
        """The saved file failed at boot or in the loop: rename it to <path>.bad (for the user to look at),
        go back to DEFAULTS keeping the Hall calibration, and say so (returned and in load_errors)."""
        bad = self.path + ".bad"
        self._quietly(self.fs.remove, bad)
        moved = self._quietly(self.fs.rename, self.path, bad)
        self.reset_to_defaults()
        msg = "config file %s %s (%s); running on defaults with the Hall calibration kept" % (
            self.path,
            "set aside as " + bad if moved else "could not be set aside",
            why[:80],
        )
        self._note(msg)
        return msg

    # -- boot guard ----------------------------------------------------------------
    def boot_begin(self, max_failed=2):
        """Count this boot against the saved config (main.py). When `max_failed` boots in a row
        never reached boot_ok() (the glove reset or hung during start-up: a boot loop), the saved
        file is set aside instead. Returns the set-aside message, or None."""
        self._boot_pending = False
        if not self.from_file:
            return None  # only a saved config can make every boot fail
        p = self.path + ".boots"
        n = 0
        try:
            with self.fs.open(p, "rb") as f:
                n = int(f.read(8).decode() or "0")
        except Exception:  # absent or unreadable: no failed boot counted
            n = 0
        if n >= max_failed:
            self._quietly(self.fs.remove, p)
            return self.set_aside("%d boots in a row did not reach a stable loop" % n)
        try:
            f = self.fs.open(p, "w")
            try:
                f.write(str(n + 1))
            finally:
                f.close()
            self._boot_pending = True
        except OSError:
            pass
        return None

    def boot_ok(self):
        """This boot looped for a while on the saved config: forget the failed-boot count (App calls it once)."""
        if self._boot_pending:
            self._boot_pending = False
            self._quietly(self.fs.remove, self.path + ".boots")

    # -- get / set -------------------------------------------------------------
    def get(self, key):
        if key == "" or key == "*":
            return self.data
        c, i = _walk(self.data, key)
        return c[i]

    def get_text(self, key):
        """ "key=<json>" for CONFIG_VALUE."""
        return key + "=" + json.dumps(self.get(key))

    def set_text(self, text):
        """Apply "key=<json value>"; returns the key. Raises ConfigError only; config unchanged then."""
        eq = text.find("=")
        if eq <= 0:
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, "expected key=<json value>")
        key = text[:eq].strip()
        try:
            value = json.loads(text[eq + 1 :])
        except Exception:  # ValueError, or recursion on a deeply nested value
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, key[:64] + ": value is not valid JSON")
        self.set(key, value)
        return key

    def set(self, key, value):
        if key in READ_ONLY:
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, key + " is read-only")
        if key == "" or key == "*":
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, "set one key (or one section), not the whole config")
        self._set_checked(self.data, key, value)

    # -- saving ------------------------------------------------------------------
    def save(self):
        """Write the config so that a power cut at any moment leaves the old or the new file.

        1. the new file is written completely as <path>.tmp;
        2. it is renamed over <path> (atomic on LittleFS, the ESP32's filesystem, and on POSIX).
        A filesystem that cannot rename onto an existing file (FAT) takes the old file aside
        first (<path>.old), then renames, then removes it. load() -> recover() completes
        any of these steps after a cut.
        """
        fs = self.fs
        p = self.path
        tmp = p + ".tmp"
        text = json.dumps(self.data)
        f = fs.open(tmp, "w")
        try:
            f.write(text)
        finally:
            f.close()
        try:
            fs.rename(tmp, p)
            return
        except OSError:
            if fs.size(p) < 0:
                raise
        old = p + ".old"
        self._quietly(fs.remove, old)
        fs.rename(p, old)
        fs.rename(tmp, p)
        self._quietly(fs.remove, old)
