# JY61P, Hall and ERM drivers against the fakes; the re-addressing sequence.
import mptest
from glovefw import jy61p
from glovefw.erm import Erm
from glovefw.hall import Hall
from glovefw_sim.fakes import FakeADC, FakeI2C, FakeJY61P, FakePWM


def test_jy61p_reads_signed_little_endian_burst():
    bus = FakeI2C()
    d = bus.add(FakeJY61P(0x52))
    d.set_sample(-1, 2048, -32768, 32767, -16384, 7)
    imu = jy61p.JY61P(bus, 0x52)
    assert imu.read()
    assert imu.v == [-1, 2048, -32768, 32767, -16384, 7]
    assert d.get_reg(0x34) == 0xFFFF


def test_jy61p_read_allocates_nothing():
    bus = FakeI2C()
    bus.add(FakeJY61P(0x50)).set_sample(1, 2, 3, 4, 5, 6)
    imu = jy61p.JY61P(bus, 0x50)
    imu.read()
    assert mptest.assert_no_alloc(imu.read)


def test_missing_imu_is_retried_only_every_retry_loops():
    bus = FakeI2C()
    imu = jy61p.JY61P(bus, 0x55, retry_loops=10)
    assert not imu.read()
    before = imu.errors
    for _ in range(10):
        assert not imu.read()
    assert imu.errors == before  # waited, no bus traffic
    assert not imu.read()
    assert imu.errors == before + 1


def test_timeout_is_reported_as_not_ok():
    bus = FakeI2C()
    d = bus.add(FakeJY61P(0x50))
    imu = jy61p.JY61P(bus, 0x50)
    assert imu.read() and imu.ok
    d.fail = "timeout"
    assert not imu.read() and not imu.ok


def test_readdress_moves_the_imu_with_unlock_addr_save():
    bus = FakeI2C()
    bus.add(FakeJY61P(0x50))
    assert jy61p.readdress(bus, 0x50, 0x53)
    assert bus.scan() == [0x53]
    regs = [(r, v) for a, r, v in bus.writes]
    assert regs[0] == (0x69, 0xB588) and regs[1] == (0x1A, 0x53) and regs[2] == (0x00, 0x0000)


def test_readdress_without_unlock_window_changes_nothing():
    bus = FakeI2C()
    bus.add(FakeJY61P(0x50))
    jy61p.write_reg(bus, 0x50, 0x69, 0xB588)
    bus.now_s = 11.0  # more than 10 s later: re-locked
    jy61p.write_reg(bus, 0x50, 0x1A, 0x51)
    jy61p.write_reg(bus, 0x50, 0x00, 0x0000)
    assert bus.scan() == [0x50]


def test_hall_averages_and_flags_out_of_range():
    adc = FakeADC(4)
    adc.values[:] = [1000000, 1000002, 1000004, 1000006]
    h = Hall(adc, oversample=4, min_uv=150000, max_uv=3150000)
    assert h.read() == 1000003 and h.ok
    adc.set(50000)
    h.read()
    assert not h.ok


def test_erm_gain_clamp_and_all_off():
    pwms = [FakePWM() for _ in range(5)]
    e = Erm(pwms, [1.0, 0.5, 2.0, 1.0, 0.0])
    for i in range(5):
        e.set(i, 255)
    assert [p.duty for p in pwms] == [65535, 32767, 65535, 65535, 0]
    e.set(3, 999)
    assert e.duty[3] == 255
    pwms[2].fail = True
    e.all_off()  # a failing PWM does not stop the others going off
    assert [pwms[i].duty for i in (0, 1, 3, 4)] == [0, 0, 0, 0]


def test_erm_duties_over_the_usb_budget_are_scaled_down_together():
    pwms = [FakePWM() for _ in range(5)]
    e = Erm(pwms, [1.0] * 5, 3.5)
    for i in range(5):
        e.set(i, 255, False)
    mptest.assert_no_alloc(e.apply)
    out = [p.duty for p in pwms]
    assert e.limited
    assert 3.5 * 65535 * (1 - 1 / 2000) - 10 <= sum(out) <= 3.5 * 65535, sum(out)
    assert max(out) - min(out) <= 1  # same factor for every motor
    # unequal duties keep their ratios
    for i, d in enumerate((255, 230, 40, 200, 255)):  # sum 3.84 > 3.5
        e.set(i, d)
    out = [p.duty for p in pwms]
    want = e.want_u16
    assert sum(out) <= 3.5 * 65535 and e.limited
    lim = e.limit_u16
    for i in range(5):
        share = want[i] * lim / sum(want)  # the exact proportional share
        assert out[i] <= share and share - out[i] <= 1 + share / 2000, (out, want)


def test_erm_duties_within_the_budget_are_unchanged_and_gains_count():
    pwms = [FakePWM() for _ in range(5)]
    e = Erm(pwms, [1.0, 1.0, 1.0, 0.5, 0.0], 3.5)
    for i in range(5):
        e.set(i, 255)
    assert [p.duty for p in pwms] == [65535, 65535, 65535, 32767, 0] and not e.limited
    e.set_gains([1.0, 1.0, 1.0, 2.0, 1.0])  # ring at gain 2: its duty saturates at full
    e.set(3, 255)
    e.set(4, 128)
    assert sum(p.duty for p in pwms) <= 3.5 * 65535 and e.limited
    e.set_max_total(5.0)
    e.apply()
    assert [p.duty for p in pwms] == [65535, 65535, 65535, 65535, 32896] and not e.limited
    e.set_max_total(0.0)
    e.apply()
    assert [p.duty for p in pwms] == [0] * 5
