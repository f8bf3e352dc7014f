# The glove program: fixed-rate loop (ticks_us deadlines), sensors -> fusion
# -> STATE frames, host commands, ERM watchdog, crash-restart. The entry point
# on the glove is firmware/main.py (config, board, link, then App).
#
# Result codes, STATE flag bits, STATUS reasons and the IMU/ERM order come from
# wire.py, generated from protocol/glove_protocol.json (no copies here).
#
# The steady-state iteration (step) allocates nothing: drivers read into
# preallocated buffers, the maths is small ints (filters.py) and the link
# packs into preallocated frames. tests/firmware/mp/test_app.py runs step()
# under micropython.heap_lock().
import gc
import sys

from glovefw import wire
from glovefw import filters as F
from glovefw import selftest
from glovefw.compat import const, sleep_ms, sleep_us, ticks_add, ticks_diff, ticks_us
from glovefw.config import Config, ConfigError, deep_copy
from glovefw.derive import Derived
from glovefw.erm import Erm
from glovefw.fusion import Fusion
from glovefw.hall import Hall
from glovefw.jy61p import JY61P, NoBus

FW_VERSION = (0, 4, 0)

OK = wire.RESULT_OK
BAD_ARGUMENT = wire.RESULT_BAD_ARGUMENT
FAILED = wire.RESULT_FAILED
_MAX_CMDS_PER_LOOP = const(4)
_GC_SLACK_US = const(2500)  # collect only when this much time is left before the deadline
_QUICK_CRASHES = const(3)  # crashes in a row that set a saved config aside
_STABLE_S = const(5)  # seconds of looping after which a boot counts as good (config.boot_ok)


def format_exc(e):
    try:
        import io

        s = io.StringIO()
        sys.print_exception(e, s)  # MicroPython
        return s.getvalue()
    except AttributeError:
        import traceback

        return "".join(traceback.format_exception(type(e), e, e.__traceback__))


def _cd(x):
    """1e-4 deg -> centidegrees, rounded."""
    return (x + 50) // 100


class App:
    def __init__(self, hw, link, cfg=None, collect=True):
        self.hw = hw
        self.link = link
        self.cfg = cfg or Config()
        self.collect = collect
        self.on_tick = None  # twin/test hook: f(now_us) before the sensors are read
        self.stop = False
        self.restarts = 0
        self.overruns = 0
        self.loops = 0
        self.imu_ok = 0
        self.flags = 0
        self.last_t = ticks_us()
        self.t_haptics = self.last_t
        self.wd_tripped = True
        self.zero_seq = -1
        self.cal_seq = -1
        self.cal_step = 0
        self.cal_left = 0
        self.cal_n = 0
        self.cal_sum = 0
        self.cal_open = None
        self.cal_pinched = None
        self.cal_rot_sum = 0  # thumb rotation during the pinched capture (pinch anchor)
        self.cal_rot = None
        self.loop_us = 0
        self.st = selftest.Result()
        self.stable_loops = -1  # loops after which cfg.boot_ok() is called (-1: not armed)
        self._fusion_cfg = None
        self._imu_cfg = None
        self.imus = []
        self.fusion = None
        c = self.cfg.data
        self.hall = Hall(hw.adc)
        self.pinch = F.Pinch(c["hall"]["h_low_uv"], c["hall"]["h_high_uv"], 16384)
        self.erm = Erm(hw.pwms, c["erm"]["gain"], c["erm"]["max_total_duty"])
        self.erm.all_off()
        self.apply_config()

    # -- configuration ----------------------------------------------------
    def apply_config(self):
        """Install cfg.data (already checked by Config, see glovefw.derive)."""
        c = self.cfg.data
        d = Derived(c)
        self.period_us = d.period_us
        self.wd_us = d.wd_us
        f = c["fusion"]
        key = (f, c["loop_hz"])  # windows in seconds become loop counts at the loop rate
        if key != self._fusion_cfg:
            if self.fusion is None:
                self.fusion = Fusion(f, c["loop_hz"])
            else:
                self.fusion.configure(f, c["loop_hz"])
            self._fusion_cfg = (deep_copy(f), c["loop_hz"])
        if d.imu_key != self._imu_cfg:
            buses = self.hw.buses
            nobus = NoBus()
            self.imus = []
            for m in c["imus"]:
                b = buses[m["bus"]] if m["bus"] < len(buses) else None
                self.imus.append(JY61P(b if b is not None else nobus, m["addr"], m["name"], f["imu_retry_loops"]))
            self._imu_cfg = d.imu_key
        self.hall.n = d.hall_n
        self.hall.min_uv = d.hall_min
        self.hall.max_uv = d.hall_max
        self.pinch.set_thresholds(d.h_low, d.h_high)
        self.pinch.beta = d.pinch_beta
        self.erm.set_gains(c["erm"]["gain"])
        self.erm.set_max_total(c["erm"]["max_total_duty"])

    def _log_config_errors(self):
        for line in self.cfg.load_errors:
            self.link.send_log(30, line)
        self.cfg.load_errors = []

    def set_config_aside(self, why):
        """The saved config made the loop crash: defaults (Hall calibration kept), file renamed, LOG."""
        self.cfg.set_aside(why)
        self._fusion_cfg = None
        self.apply_config()
        self._log_config_errors()

    # -- boot and self-test -------------------------------------------------
    def self_test(self, reason):
        selftest.run(self.imus, self.hall, self.hw.pwms, self.st)
        st = self.st
        self.link.send_status(
            reason,
            st.imu_present,
            st.imu_sane,
            st.hall_ok,
            st.hall_uv,
            st.erm_ok,
            self.cfg.data["loop_hz"],
            self.restarts,
            st.free_heap,
        )
        return st

    def boot(self, stable_s=_STABLE_S):
        """Motors off, the config's LOG lines, the boot self-test; arms cfg.boot_ok() after stable_s."""
        self.erm.all_off()
        self._log_config_errors()
        st = self.self_test(wire.REASON_BOOT)
        self.last_t = ticks_us()
        self.stable_loops = self.loops + stable_s * self.cfg.data["loop_hz"]
        return st

    # -- one loop iteration (allocation-free) -------------------------------
    def step(self, now):
        dt = ticks_diff(now, self.last_t)
        self.last_t = now
        if dt < 0:
            dt = 0
        if self.on_tick is not None:
            self.on_tick(now)
        ok = 0
        bit = 1
        for imu in self.imus:
            if imu.read():
                ok |= bit
            bit <<= 1
        self.imu_ok = ok
        hall = self.hall
        hall.read()
        pinch = self.pinch.update(hall.uv)
        fu = self.fusion
        fu.update(self.imus, dt, pinch)  # a Hall contact anchors the thumb rotation
        link = self.link
        for _ in range(_MAX_CMDS_PER_LOOP):
            t = link.poll()
            if not t:
                break
            self.handle(t, now)
        if not self.wd_tripped and ticks_diff(now, self.t_haptics) > self.wd_us:
            self.erm.all_off()
            self.wd_tripped = True
        if self.cal_left > 0:
            self._cal_sample(hall.uv)
        if self.zero_seq >= 0 and fu.zero_left == 0:
            link.send_ack(wire.MSG_ZERO, self.zero_seq, OK, fu.zero_n)
            self.zero_seq = -1
        if self.loops == self.stable_loops:
            self.cfg.boot_ok()  # once per boot: the saved config survived a few seconds of looping
        flags = 0
        if self.wd_tripped:
            flags |= wire.FLAG_WATCHDOG
        if fu.zero_left > 0 or self.cal_left > 0:
            flags |= wire.FLAG_CALIBRATING
        if self.restarts:
            flags |= wire.FLAG_RESTARTED
        if not hall.ok:
            flags |= wire.FLAG_HALL_RANGE
        self.flags = flags
        b = fu.bend_e4
        d = self.erm.out_u16  # applied duty: after the gain and the USB power cap
        loop_us = ticks_diff(ticks_us(), now)
        self.loop_us = loop_us
        link.send_state(
            now,
            loop_us,
            self.overruns,
            ok,
            flags,
            _cd(b[0]),
            _cd(b[1]),
            _cd(b[2]),
            _cd(b[3]),
            _cd(fu.thumb_bend_e4),
            _cd(fu.thumb_rot_e4),
            pinch,
            hall.uv,
            d[0] >> 8,
            d[1] >> 8,
            d[2] >> 8,
            d[3] >> 8,
            d[4] >> 8,
            _cd(fu.thumb_drift_e4),
        )
        self.loops += 1

    # -- host commands --------------------------------------------------------
    def handle(self, t, now):
        link = self.link
        seq = link.cmd_seq
        if t == wire.MSG_HAPTICS:
            erm = self.erm
            for i in range(5):
                erm.set(i, link.cmd_u8(i), False)
            erm.apply()  # one write per motor, within erm.max_total_duty
            self.t_haptics = now
            self.wd_tripped = False
        elif t == wire.MSG_PING:
            link.send_version(link.cmd_u16(0), self.cfg.data["glove_id"], FW_VERSION)
        elif t == wire.MSG_CONFIG_GET:
            self._config_get(seq)
        elif t == wire.MSG_CONFIG_SET:
            self._config_set(seq)
        elif t == wire.MSG_CONFIG_SAVE:
            try:
                self.cfg.save()
                link.send_ack(t, seq, OK, 0)
            except OSError as e:
                link.send_ack(t, seq, FAILED, e.args[0] if e.args else 0)
        elif t == wire.MSG_ZERO:
            if not (self.imu_ok & 1):
                link.send_ack(t, seq, FAILED, 0)  # no hand IMU: nothing to zero against
            elif self.fusion.zero_left > 0:
                link.send_ack(t, seq, wire.RESULT_BUSY, 0)
            else:
                self.fusion.start_zero()
                self.zero_seq = seq  # ACK when the averaging is done
        elif t == wire.MSG_CALIBRATE:
            self._calibrate(seq, link.cmd_u8(0))
        elif t == wire.MSG_SELFTEST:
            self.self_test(wire.REASON_REQUEST)
        elif t == wire.MSG_REPL:
            magic = link.cmd_u16(0) | (link.cmd_u16(2) << 16)
            if magic == wire.REPL_MAGIC:
                self.erm.all_off()
                link.send_ack(t, seq, OK, 0)
                self.stop = True
            else:
                link.send_ack(t, seq, BAD_ARGUMENT, 0)
        else:
            link.send_ack(t, seq, wire.RESULT_UNKNOWN_COMMAND, 0)

    def _config_get(self, seq):
        link = self.link
        try:
            key = link.cmd_text()
        except (UnicodeError, ValueError):
            link.send_config_value(seq, BAD_ARGUMENT, "key is not UTF-8")
            return
        try:
            text = self.cfg.get_text(key)
        except ConfigError as e:
            link.send_config_value(seq, e.code, key + ": " + e.msg)
            return
        if len(text) > wire.CONFIG_VALUE_TEXT_MAX:
            link.send_config_value(seq, FAILED, key + ": value too long for one frame; get a sub-key")
            return
        link.send_config_value(seq, OK, text)

    def _config_set(self, seq):
        link = self.link
        try:
            text = link.cmd_text()
        except (UnicodeError, ValueError):
            link.send_config_value(seq, BAD_ARGUMENT, "text is not UTF-8")
            return
        before = deep_copy(self.cfg.data)
        try:
            key = self.cfg.set_text(text)
            self.apply_config()
        except ConfigError as e:
            link.send_config_value(seq, e.code, e.msg[: wire.CONFIG_VALUE_TEXT_MAX])
            return
        except Exception as e:  # a check that missed something: the old config stays in force
            self.cfg.data = before
            self._fusion_cfg = None
            self.apply_config()
            link.send_config_value(seq, FAILED, ("not applied (%s: %s)" % (type(e).__name__, e))[:200])
            return
        out = self.cfg.get_text(key)
        if len(out) > wire.CONFIG_VALUE_TEXT_MAX:
            out = key + "=..."
        link.send_config_value(seq, OK, out)

    def _calibrate(self, seq, step):
        link = self.link
        mt = wire.MSG_CALIBRATE
        if step == wire.CAL_CANCEL:
            self.cal_left = 0
            self.cal_seq = -1
            self.cal_open = self.cal_pinched = None
            self.fusion.anchoring = True
            link.send_ack(mt, seq, OK, 0)
        elif step == wire.CAL_OPEN or step == wire.CAL_PINCHED:
            if self.cal_left > 0:
                link.send_ack(mt, seq, wire.RESULT_BUSY, 0)
                return
            n = self.cfg.data["hall"]["cal_samples"]
            self.fusion.anchoring = False  # the pinched capture measures the pinch rotation: no anchor
            self.cal_step = step
            self.cal_n = n
            self.cal_left = n
            self.cal_sum = 0
            self.cal_rot_sum = 0
            self.cal_seq = seq
        elif step == wire.CAL_APPLY:
            if self.cal_left > 0:
                link.send_ack(mt, seq, wire.RESULT_BUSY, 0)
                return
            o = self.cal_open
            p = self.cal_pinched
            h = self.cfg.data["hall"]
            if o is None or p is None or abs(p - o) < h["cal_min_span_uv"]:
                link.send_ack(mt, seq, FAILED, 0 if o is None or p is None else p - o)
                return
            lo = int(o + h["cal_low_frac"] * (p - o))
            hi = int(o + h["cal_high_frac"] * (p - o))
            before = deep_copy(self.cfg.data)
            try:
                self.cfg.set("hall.h_low_uv", lo)
                self.cfg.set("hall.h_high_uv", hi)
                if self.cal_rot is not None:  # the thumb rotation at contact anchors it later
                    self.cfg.set("fusion.pinch_rot_deg", self.cal_rot)
            except ConfigError:
                self.cfg.data = before  # both thresholds or neither
                link.send_ack(mt, seq, FAILED, 0)
                return
            self.apply_config()
            self.fusion.anchoring = True
            link.send_log(
                20,
                "hall calibrated: open %d uV, pinched %d uV -> h_low_uv=%d h_high_uv=%d, "
                "pinch_rot_deg=%s (CONFIG_SAVE to keep)" % (o, p, lo, hi, self.cfg.data["fusion"]["pinch_rot_deg"]),
            )
            link.send_ack(mt, seq, OK, hi)
        else:
            link.send_ack(mt, seq, BAD_ARGUMENT, step)

    def _cal_sample(self, uv):
        self.cal_sum += uv
        self.cal_rot_sum += self.fusion.thumb_rot_e4
        self.cal_left -= 1
        if self.cal_left == 0:
            n = self.cal_n
            mean = (self.cal_sum + n // 2) // n
            if self.cal_step == wire.CAL_OPEN:
                self.cal_open = mean
            else:
                self.cal_pinched = mean
                r = self.cal_rot_sum / n / F.DEG_E4  # float: outside the streaming path
                self.cal_rot = -90.0 if r < -90 else (90.0 if r > 90 else round(r, 2))
            self.link.send_ack(wire.MSG_CALIBRATE, self.cal_seq, OK, mean)
            self.cal_seq = -1

    # -- the fixed-rate loop --------------------------------------------------
    def _loop(self):
        period = self.period_us
        next_t = ticks_add(ticks_us(), period)
        while not self.stop:
            now = ticks_us()
            wait = ticks_diff(next_t, now)
            if wait > 2000:
                # whole milliseconds by sleep_ms (yields to the RTOS: USB, idle
                # task), the rest by sleep_us (busy-waits to the microsecond)
                sleep_ms(wait // 1000 - 1)
                wait = ticks_diff(next_t, ticks_us())
            if wait > 0:
                sleep_us(wait)
            now = ticks_us()
            self.step(now)
            if self.period_us != period:  # loop_hz changed by CONFIG_SET
                period = self.period_us
                next_t = now
            next_t = ticks_add(next_t, period)
            left = ticks_diff(next_t, ticks_us())
            if left < 0:
                self.overruns += 1
                if left < -period:
                    next_t = ticks_add(ticks_us(), period)  # far behind: resynchronise, no burst
            elif self.collect and left > _GC_SLACK_US:
                gc.collect()

    def run(self):
        """Loop until a REPL command; a crash is logged, motors go off, the loop restarts.

        KeyboardInterrupt (mpremote's Ctrl-C) is not caught: motors off, then it
        propagates so the REPL comes back.
        """
        quick = 0  # crashes in a row (less than 10 s of looping between two)
        crash_loops = 0
        try:
            while not self.stop:
                try:
                    self._loop()
                except Exception as e:  # KeyboardInterrupt is not an Exception
                    self.erm.all_off()
                    self.wd_tripped = True
                    self.restarts += 1
                    if self.loops - crash_loops > 10 * self.cfg.data["loop_hz"]:
                        quick = 0
                    crash_loops = self.loops
                    quick += 1
                    try:
                        head = "loop crashed, restarting: %s: %s\n" % (type(e).__name__, e)
                        tb = format_exc(e)
                        room = wire.LOG_TEXT_MAX - len(head)
                        self.link.send_log(40, (head + (tb[-room:] if room > 0 else ""))[: wire.LOG_TEXT_MAX])
                        if quick == _QUICK_CRASHES and self.cfg.from_file:
                            # crashing again and again on a saved config: run on the defaults instead
                            self.set_config_aside("the loop crashed %d times: %s" % (quick, type(e).__name__))
                        self.self_test(wire.REASON_RESTART)
                    except Exception:
                        pass
                    sleep_us(100000 if quick < 5 else 1000000)
                    self.last_t = ticks_us()
        finally:
            self.erm.all_off()
