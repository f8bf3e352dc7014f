# A complete emulated glove: fake buses/ADC/PWMs fed by the hand model and the
# real firmware App on top. Used by the firmware tests, the twin and the bench.
from glovefw.app import App
from glovefw.board import Hardware
from glovefw.compat import ticks_diff
from glovefw.config import Config
from glovefw_sim.fakes import FakeADC, FakeI2C, FakeJY61P, FakePWM
from glovefw_sim.handmodel import HandModel


class Rig:
    def __init__(
        self,
        link,
        motion="rest",
        seed=1,
        noise=None,
        cfg=None,
        model=None,
        config_path="config.json",
        collect=True,
        missing=(),
    ):
        self.cfg = cfg or Config(config_path)
        c = self.cfg.data
        self.buses = [FakeI2C(), FakeI2C()]
        self.imus = []
        for _i, m in enumerate(c["imus"]):
            d = FakeJY61P(m["addr"])
            if m["name"] not in missing:
                self.buses[m["bus"]].add(d)
            self.imus.append(d)
        self.adc = FakeADC()
        self.pwms = [FakePWM(freq=c["erm"]["pwm_freq_hz"]) for _ in range(5)]
        self.model = model or HandModel(motion, seed=seed, noise=noise)
        self.hw = Hardware(self.buses, self.adc, self.pwms)
        self.app = App(self.hw, link, self.cfg, collect=collect)
        self.app.on_tick = self.on_tick
        self.t_s = 0.0
        self._last = None
        self.push(0.0)

    def push(self, t_s):
        """Sample the hand model at t_s and load the fake sensors (allocates: outside heap_lock)."""
        self.t_s = t_s
        raw = self.model.sample(t_s)
        for i in range(6):
            r = raw[i]
            self.imus[i].set_sample(r[0], r[1], r[2], r[3], r[4], r[5])
        self.adc.set(self.model.hall_uv)

    def on_tick(self, now_us):
        """App hook in real-time runs (twin): model time follows the device ticks (unwrapped)."""
        if self._last is None:
            self._last = now_us
        d = ticks_diff(now_us, self._last)
        self._last = now_us
        self.push(self.t_s + d / 1e6)

    def erm_duty(self):
        """Captured PWM duties 0..1 (thumb, index, middle, ring, little)."""
        return [p.duty / 65535 for p in self.pwms]
