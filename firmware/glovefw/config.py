# Glove configuration: DEFAULTS (defaults.py) merged with /config.json,
# dotted-key get/set with validation, and save. Runs outside the hot loop
# (floats and allocation are fine here).
import json

from glovefw.defaults import DEFAULTS

OK = 0
BAD_ARGUMENT = 1
UNKNOWN_KEY = 2
FAILED = 3

# (min, max) per dotted key; "*" matches any list index.
RANGES = {
    "version": (1, 1),
    "loop_hz": (10, 200),
    "pins.*.gpio": (0, 48),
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
    "hall.cal_samples": (1, 1000),
    "hall.cal_low_frac": (0.0, 1.0),
    "hall.cal_high_frac": (0.0, 1.0),
    "hall.cal_min_span_uv": (1000, 3600000),
}
IMU_NAMES = ("hand", "thumb", "index", "middle", "ring", "little")
READ_ONLY = ("version",)


class ConfigError(ValueError):
    def __init__(self, code, msg):
        super().__init__(msg)
        self.code = code
        self.msg = msg


def deep_copy(v):
    if isinstance(v, dict):
        return {k: deep_copy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [deep_copy(x) for x in v]
    return v


def merge(base, over, where=""):
    """Values of `over` replace those of `base` where the key exists in base; returns base."""
    for k, v in over.items():
        key = where + k
        if k not in base:
            raise ConfigError(UNKNOWN_KEY, "unknown key " + key)
        if isinstance(base[k], dict) and isinstance(v, dict):
            merge(base[k], v, key + ".")
        else:
            base[k] = v
    return base


def _range_for(path):
    parts = path.split(".")
    for pat, rng in RANGES.items():
        pp = pat.split(".")
        if len(pp) != len(parts):
            continue
        ok = True
        for a, b in zip(pp, parts):
            if a != "*" and a != b:
                ok = False
                break
        if ok:
            return rng
    return None


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check(ref, v, path):
    if isinstance(ref, bool):
        if not isinstance(v, bool):
            raise ConfigError(BAD_ARGUMENT, path + ": expected true/false")
        return
    if isinstance(ref, dict):
        if not isinstance(v, dict):
            raise ConfigError(BAD_ARGUMENT, path + ": expected an object")
        for k in ref:
            if k not in v:
                raise ConfigError(BAD_ARGUMENT, path + "." + k + ": missing")
            _check(ref[k], v[k], path + "." + k)
        for k in v:
            if k not in ref:
                raise ConfigError(UNKNOWN_KEY, path + "." + k + ": unknown key")
        return
    if isinstance(ref, list):
        if not isinstance(v, list) or len(v) != len(ref):
            raise ConfigError(BAD_ARGUMENT, "%s: expected a list of %d" % (path, len(ref)))
        for i in range(len(ref)):
            _check(ref[i], v[i], path + "." + str(i))
        return
    if isinstance(ref, str):
        if not isinstance(v, str) or len(v) > 32:
            raise ConfigError(BAD_ARGUMENT, path + ": expected a string of at most 32 characters")
        return
    if isinstance(ref, int):
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(BAD_ARGUMENT, path + ": expected an integer")
    elif isinstance(ref, float):
        if not _is_num(v):
            raise ConfigError(BAD_ARGUMENT, path + ": expected a number")
    rng = _range_for(path)
    if rng is not None and not (rng[0] <= v <= rng[1]):
        raise ConfigError(BAD_ARGUMENT, "%s: %r outside %r..%r" % (path, v, rng[0], rng[1]))


def validate(cfg):
    """Raise ConfigError (with a result code) unless cfg is a complete valid config."""
    for k in DEFAULTS:
        if k not in cfg:
            raise ConfigError(BAD_ARGUMENT, k + ": missing")
        _check(DEFAULTS[k], cfg[k], k)
    for k in cfg:
        if k not in DEFAULTS:
            raise ConfigError(UNKNOWN_KEY, k + ": unknown key")
    seen = []
    for i, imu in enumerate(cfg["imus"]):
        if imu["name"] != IMU_NAMES[i]:
            raise ConfigError(BAD_ARGUMENT, "imus.%d.name: must be %s" % (i, IMU_NAMES[i]))
        key = (imu["bus"], imu["addr"])
        if key in seen:
            raise ConfigError(BAD_ARGUMENT, "imus.%d: bus %d address 0x%02x is used twice" % (i, key[0], key[1]))
        seen.append(key)
    f = cfg["fusion"]
    if f["acc_mag_tol_high_g"] <= f["acc_mag_tol_low_g"]:
        raise ConfigError(BAD_ARGUMENT, "fusion.acc_mag_tol_high_g must exceed acc_mag_tol_low_g")
    if f["rate_high_dps"] <= f["rate_low_dps"]:
        raise ConfigError(BAD_ARGUMENT, "fusion.rate_high_dps must exceed rate_low_dps")
    if f["hand_rate_high_dps"] <= f["hand_rate_low_dps"]:
        raise ConfigError(BAD_ARGUMENT, "fusion.hand_rate_high_dps must exceed hand_rate_low_dps")
    for a in ("hand_accel", "rate_accel"):
        if f[a + "_high_dps2"] <= f[a + "_low_dps2"]:
            raise ConfigError(BAD_ARGUMENT, "fusion.%s_high_dps2 must exceed %s_low_dps2" % (a, a))
    if 0 < f["bias_time_constant_s"] < 1.0:
        raise ConfigError(BAD_ARGUMENT, "fusion.bias_time_constant_s: 0 (off) or 1..1000 s")
    if f["proj_high_g"] <= f["proj_low_g"]:
        raise ConfigError(BAD_ARGUMENT, "fusion.proj_high_g must exceed proj_low_g")
    if f["rot_proj_high_g"] <= f["rot_proj_low_g"]:
        raise ConfigError(BAD_ARGUMENT, "fusion.rot_proj_high_g must exceed rot_proj_low_g")
    h = cfg["hall"]
    if h["h_low_uv"] == h["h_high_uv"]:
        raise ConfigError(BAD_ARGUMENT, "hall.h_low_uv and hall.h_high_uv must differ")
    if h["max_uv"] <= h["min_uv"]:
        raise ConfigError(BAD_ARGUMENT, "hall.max_uv must exceed hall.min_uv")
    gpios = [p["gpio"] for p in cfg["pins"].values()]
    for g in gpios:
        if gpios.count(g) > 1:
            raise ConfigError(BAD_ARGUMENT, "pins: GPIO %d is assigned twice" % g)
    return cfg


def _walk(cfg, key):
    """(container, index) of a dotted key; raises ConfigError(UNKNOWN_KEY)."""
    parts = key.split(".")
    node = cfg
    for i, p in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, dict):
            if p not in node:
                raise ConfigError(UNKNOWN_KEY, "unknown key " + key)
            if last:
                return node, p
            node = node[p]
        elif isinstance(node, list):
            try:
                j = int(p)
            except ValueError:
                raise ConfigError(UNKNOWN_KEY, "unknown key " + key)
            if not 0 <= j < len(node):
                raise ConfigError(UNKNOWN_KEY, "unknown key " + key)
            if last:
                return node, j
            node = node[j]
        else:
            raise ConfigError(UNKNOWN_KEY, "unknown key " + key)
    raise ConfigError(UNKNOWN_KEY, "unknown key " + key)


class Config:
    def __init__(self, path="/config.json"):
        self.path = path
        self.data = deep_copy(DEFAULTS)
        self.load_error = None

    def load(self):
        """Merge the saved file over DEFAULTS; a bad file is reported and ignored."""
        try:
            with open(self.path) as f:
                saved = json.load(f)
        except OSError:
            return False  # no saved config: DEFAULTS
        except ValueError as e:
            self.load_error = "config file %s is not valid JSON (%s); using defaults" % (self.path, e)
            return False
        try:
            cand = merge(deep_copy(DEFAULTS), saved)
            validate(cand)
        except ConfigError as e:
            self.load_error = "config file %s rejected (%s); using defaults" % (self.path, e.msg)
            return False
        self.data = cand
        return True

    def get(self, key):
        if key == "" or key == "*":
            return self.data
        c, i = _walk(self.data, key)
        return c[i]

    def get_text(self, key):
        """ "key=<json>" for CONFIG_VALUE."""
        return key + "=" + json.dumps(self.get(key))

    def set_text(self, text):
        """Apply "key=<json value>"; returns the key. Raises ConfigError; config unchanged then."""
        eq = text.find("=")
        if eq <= 0:
            raise ConfigError(BAD_ARGUMENT, "expected key=<json value>")
        key = text[:eq].strip()
        try:
            value = json.loads(text[eq + 1 :])
        except ValueError:
            raise ConfigError(BAD_ARGUMENT, key + ": value is not valid JSON")
        self.set(key, value)
        return key

    def set(self, key, value):
        if key in READ_ONLY:
            raise ConfigError(BAD_ARGUMENT, key + " is read-only")
        cand = deep_copy(self.data)
        c, i = _walk(cand, key)
        old = c[i]
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        c[i] = value
        validate(cand)
        self.data = cand

    def save(self):
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.data, f)
        import os

        try:
            os.remove(self.path)
        except OSError:
            pass
        os.rename(tmp, self.path)
