# What the loop derives from a config, and the check that it can hold it.
#
# App.apply_config installs Derived(cfg) and rebuilds the fusion from
# cfg["fusion"]; check(cfg) builds the same objects as a trial first. A config
# is accepted only if that trial raises nothing and every number in the built
# objects fits what the loop computes with: ints inside the small-int range
# (|v| < 2**30: no heap allocation, no overflow into long ints on the ESP32),
# floats finite. So a new config key needs no rule of its own here: whatever
# Fusion.configure (or Derived) makes of it is checked. Rules that depend on
# how two derived values are multiplied in the loop are listed in _products.
from glovefw import filters as F
from glovefw import wire
from glovefw.config import ConfigError
from glovefw.erm import Erm
from glovefw.fusion import Fusion

_SMALL = 1 << 30
_MAX_DEPTH = 4
_INF = float("inf")


class Derived:
    """The loop's parameters from a config, in the units the loop uses (ints)."""

    def __init__(self, c):
        self.period_us = 1000000 // c["loop_hz"]
        self.wd_us = c["erm"]["watchdog_ms"] * 1000
        h = c["hall"]
        self.hall_n = h["oversample"]
        self.hall_min = h["min_uv"]
        self.hall_max = h["max_uv"]
        self.h_low = h["h_low_uv"]
        self.h_high = h["h_high_uv"]
        self.pinch_beta = int(h["lowpass_beta"] * 32768 + 0.5)
        self.cal_max_sum = h["cal_samples"] * 3600000
        self.imu_key = [(m["bus"], m["addr"]) for m in c["imus"]] + [c["fusion"]["imu_retry_loops"]]


def _holds(v, where, depth):
    """None if every number reachable from v fits the loop, else a description of the first that does not."""
    tv = type(v)
    if tv is int:
        return None if -_SMALL <= v < _SMALL else "%s = %s exceeds the loop's small ints" % (where, _num(v))
    if tv is float:
        return None if v == v and v not in (_INF, -_INF) else where + " is not finite"
    if isinstance(v, bool) or v is None or isinstance(v, str) or depth >= _MAX_DEPTH:
        return None
    if isinstance(v, (list, tuple)):
        if not v:
            return None
        if type(v[0]) is int:  # a buffer of ints: its extremes decide (and min/max run at C speed)
            try:
                lo = min(v)
                hi = max(v)
            except TypeError:
                lo = hi = None
            if type(lo) is int and type(hi) is int:
                if -_SMALL <= lo and hi < _SMALL:
                    return None
                return "%s = %s exceeds the loop's small ints" % (where, _num(hi if hi >= _SMALL else lo))
        for x in v:
            r = _holds(x, where, depth + 1)
            if r:
                return r
        return None
    d = getattr(v, "__dict__", None)
    if d:
        for k in d:
            x = d[k]
            if type(x) is int and -_SMALL <= x < _SMALL:
                continue  # the common case, without a call
            r = _holds(x, where + "." + k, depth + 1)
            if r:
                return r
    return None


def _num(v):
    s = str(v)
    return s if len(s) <= 12 else s[:5] + "...(%d digits)" % len(s)


def _products(fusion):
    """Products the loop forms from two derived values, which must stay small ints too."""
    for f in getattr(fusion, "filt", ()):
        k = getattr(f, "bias_k", 0)
        # CompFilter's bias integral multiplies a correction (clamped to +-65535) by bias_k
        if 65535 * k >= _SMALL:
            return "the online bias gain (%d) times the largest correction exceeds the loop's small ints" % k
    return None


def build(cfg, fusion=True):
    """The objects the loop would run with (raises what building them raises); fusion=False skips the Fusion."""
    d = Derived(cfg)
    fu = Fusion(cfg["fusion"], cfg["loop_hz"]) if fusion else None
    pinch = F.Pinch(d.h_low, d.h_high, d.pinch_beta)
    erm = Erm([None] * len(wire.ERM_NAMES), cfg["erm"]["gain"], cfg["erm"]["max_total_duty"])
    return d, fu, pinch, erm


_fusion_ok = [None]  # the last "fusion" section that passed: CONFIG_SET of another key skips its trial


def check(cfg):
    """Raise ConfigError(BAD_ARGUMENT) unless the loop can run on cfg."""
    f = cfg["fusion"]
    key = (f, cfg["loop_hz"])  # the fusion's windows in seconds become loop counts at the rate
    new_fusion = key != _fusion_ok[0]
    try:
        objs = build(cfg, new_fusion)
    except ConfigError:
        raise
    except Exception as e:  # OverflowError, ZeroDivisionError, ValueError... from a derived value
        raise ConfigError(
            wire.RESULT_BAD_ARGUMENT, "the loop cannot derive its parameters from it (%s: %s)" % (type(e).__name__, e)
        )
    for name, o in zip(("config", "fusion", "pinch", "erm"), objs):
        if o is None:
            continue
        r = _holds(o, name, 0)
        if r:
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, r)
    if new_fusion:
        r = _products(objs[1])
        if r:
            raise ConfigError(wire.RESULT_BAD_ARGUMENT, r)
        _fusion_ok[0] = (dict(f), cfg["loop_hz"])
