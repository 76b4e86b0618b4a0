"""The PCA9685 driver against the register model: init sequence, prescale, block writes."""

from __future__ import annotations

import pytest

from hardware import pca9685 as reg
from hardware.fakes import DatasheetViolation, FakeClock, FakePCA9685Bus, Transaction
from hardware.pca9685 import PCA9685, prescale_for

A = 0x40


@pytest.mark.parametrize(
    ("freq", "prescale"), [(60.0, 101), (50.0, 121), (200.0, 30), (1526.0, 3), (24.0, 253)]
)
def test_prescale_formula(freq: float, prescale: int) -> None:
    assert prescale_for(freq) == round(25e6 / (4096 * freq)) - 1 == prescale


@pytest.mark.parametrize("freq", [10.0, 2000.0, 0.0, -60.0])
def test_prescale_outside_3_to_255_is_refused(freq: float) -> None:
    with pytest.raises(ValueError, match="frequency"):
        prescale_for(freq)


def test_init_sequence_register_by_register(bus: FakePCA9685Bus, clock: FakeClock) -> None:
    pwm = PCA9685(bus, A, frequency_hz=60.0, sleep=clock.sleep)
    pwm.init()
    writes = [t for t in bus.log if t.kind != "read_byte_data"]
    assert writes == [
        Transaction("write_byte", 0x00, None, (0x06,)),  # software reset (general call)
        Transaction("write_byte_data", A, reg.MODE2, (reg.OUTDRV,)),
        Transaction("write_byte_data", A, reg.MODE1, (reg.SLEEP | reg.AI | reg.ALLCALL,)),
        Transaction("write_byte_data", A, reg.PRE_SCALE, (101,)),  # while asleep
        Transaction("write_i2c_block_data", A, reg.ALL_LED_ON_L, (0, 0, 0, reg.FULL_BIT)),
        Transaction("write_byte_data", A, reg.MODE1, (reg.AI | reg.ALLCALL,)),  # wake
        Transaction("write_byte_data", A, reg.MODE1, (reg.RESTART | reg.AI | reg.ALLCALL,)),
    ]
    assert sum(clock.sleeps) >= 500e-6  # the oscillator wait between wake and RESTART
    assert bus.read_byte_data(A, reg.MODE1) == reg.AI | reg.ALLCALL
    assert bus.read_byte_data(A, reg.MODE2) == reg.OUTDRV
    assert bus.prescale == 101
    assert bus.frequency_hz == pytest.approx(59.84, abs=0.01)
    assert bus.outputs_running()
    assert bus.pulses_us().sum() == 0.0  # everything starts full-off


def test_init_without_the_wait_would_violate_the_datasheet(bus: FakePCA9685Bus) -> None:
    pwm = PCA9685(bus, A, sleep=lambda dt: None)  # a driver that does not wait
    with pytest.raises(DatasheetViolation, match="500 us"):
        pwm.init()


def test_init_from_a_running_chip_without_software_reset(clock: FakeClock) -> None:
    bus = FakePCA9685Bus(clock=clock)
    PCA9685(bus, A, frequency_hz=50.0, sleep=clock.sleep).init()
    PCA9685(bus, A, frequency_hz=50.0, sleep=clock.sleep).set_pulse_us(0, 1500.0)
    bus.log.clear()
    pwm = PCA9685(bus, A, frequency_hz=60.0, software_reset=False, sleep=clock.sleep)
    pwm.init()  # sleeps first, so PRE_SCALE is written while asleep
    assert all(t.kind != "write_byte" for t in bus.log)
    assert bus.prescale == 101
    assert bus.outputs_running()


def test_one_four_byte_block_write_per_channel(bus: FakePCA9685Bus, clock: FakeClock) -> None:
    pwm = PCA9685(bus, A, sleep=clock.sleep)
    pwm.init()
    bus.log.clear()
    ticks = pwm.set_pulse_us(7, 1500.0)
    assert bus.log == [
        Transaction("write_i2c_block_data", A, 0x06 + 4 * 7, (0, 0, ticks & 0xFF, ticks >> 8))
    ]
    assert ticks == round(1500.0 / pwm.tick_us) == 368
    assert bus.pulse_us(7) == pytest.approx(1500.0, abs=pwm.tick_us / 2)
    assert pwm.read_channel(7) == (0, 368)


def test_full_off_and_all_off(bus: FakePCA9685Bus, clock: FakeClock) -> None:
    pwm = PCA9685(bus, A, sleep=clock.sleep)
    pwm.init()
    for ch in range(16):
        pwm.set_ticks(ch, 1000 + ch)
    assert all(bus.pulses_us() > 0)
    pwm.channel_off(3)
    assert bus.pulse_us(3) == 0.0 and bus.counts(3)[3]  # full-off bit set
    assert bus.pulse_us(4) > 0
    pwm.set_ticks(5, 0)  # zero ticks is written as full-off
    assert bus.counts(5)[3]
    bus.log.clear()
    pwm.all_off()
    assert len(bus.log) == 1 and bus.log[0].register == reg.ALL_LED_ON_L
    assert bus.pulses_us().sum() == 0.0


def test_set_frequency_at_run_time(bus: FakePCA9685Bus, clock: FakeClock) -> None:
    pwm = PCA9685(bus, A, sleep=clock.sleep)
    pwm.init()
    pwm.set_pulse_us(0, 1500.0)
    pwm.set_frequency(50.0)  # sleep -> PRE_SCALE -> wake -> wait -> RESTART
    assert bus.prescale == 121
    assert bus.outputs_running()
    assert bus.counts(0)[1] == 368  # the channel kept its count


def test_ensure_running_reinitialises_after_a_reset(bus: FakePCA9685Bus, clock) -> None:
    pwm = PCA9685(bus, A, sleep=clock.sleep)
    pwm.init()
    assert pwm.ensure_running() is False
    bus.power_off()
    bus.power_on()  # brown-out: the chip is back in its power-up state
    assert pwm.ensure_running() is True
    assert bus.prescale == 101 and bus.outputs_running()


def test_bad_channel_and_ticks() -> None:
    pwm = PCA9685(FakePCA9685Bus(), A)
    with pytest.raises(ValueError, match="channel"):
        pwm.set_ticks(16, 10)
    with pytest.raises(ValueError, match="ticks"):
        pwm.set_ticks(0, 4096)
