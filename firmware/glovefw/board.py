# The hardware the app drives: `Hardware` (what App takes), and build(), which
# makes it from machine.I2C/ADC/PWM on the glove. `machine` is imported only in
# the functions that need it, so the sim and the tests use Hardware on CPython.
from glovefw import wire


class Hardware:
    """What the app drives: I2C buses (by index), the Hall ADC, five PWMs (None = missing)."""

    def __init__(self, buses, adc, pwms):
        self.buses = buses
        self.adc = adc
        self.pwms = pwms


def build(cfg):
    import machine

    pins = cfg["pins"]
    i2c = cfg["i2c"]
    used = [m["bus"] for m in cfg["imus"]]
    buses = []
    for b in (0, 1):
        if b not in used:
            buses.append(None)
            continue
        try:
            buses.append(
                machine.I2C(
                    b,
                    scl=machine.Pin(pins["i2c%d_scl" % b]["gpio"]),
                    sda=machine.Pin(pins["i2c%d_sda" % b]["gpio"]),
                    freq=i2c["freq_hz"],
                    timeout=i2c["timeout_us"],
                )
            )
        except Exception:
            buses.append(None)  # its IMUs report absent in the self-test and imu_ok
    try:
        adc = machine.ADC(machine.Pin(pins["hall"]["gpio"]), atten=machine.ADC.ATTN_11DB)
    except Exception:
        adc = _NoAdc()  # reads 0 uV: Hall out of range (hall_ok 0, flag bit3)
    pwms = []
    for name in wire.ERM_NAMES:
        try:
            pwms.append(
                machine.PWM(
                    machine.Pin(pins["erm_" + name]["gpio"], machine.Pin.OUT),
                    freq=cfg["erm"]["pwm_freq_hz"],
                    duty_u16=0,
                )
            )
        except Exception:
            pwms.append(None)  # reported as erm_ok bit 0 by the self-test
    return Hardware(buses, adc, pwms)


class _NoAdc:
    def read_uv(self):
        return 0


def boot_button_held():
    """BOOT (GPIO0) held low at start-up: skip the app and stay in the REPL."""
    try:
        import machine

        return machine.Pin(0, machine.Pin.IN, machine.Pin.PULL_UP).value() == 0
    except Exception:
        return False
