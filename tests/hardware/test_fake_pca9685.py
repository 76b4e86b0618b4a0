"""The PCA9685 model itself follows the datasheet (so the driver tests mean something)."""

from __future__ import annotations

import errno

import pytest

from hardware import pca9685 as reg
from hardware.fakes import DatasheetViolation, FakePCA9685Bus

A = 0x40


def test_power_up_state(bus: FakePCA9685Bus) -> None:
    assert bus.read_byte_data(A, reg.MODE1) == reg.SLEEP | reg.ALLCALL == 0x11
    assert bus.read_byte_data(A, reg.MODE2) == reg.OUTDRV
    assert bus.read_byte_data(A, reg.PRE_SCALE) == 0x1E
    for ch in range(16):
        assert bus.read_byte_data(A, reg.LED0_ON_L + 4 * ch + 3) == reg.FULL_BIT
    assert not bus.outputs_running()
    assert bus.pulses_us().sum() == 0.0


def test_prescale_write_while_awake_is_a_violation(bus: FakePCA9685Bus, clock) -> None:
    bus.write_byte_data(A, reg.PRE_SCALE, 101)  # asleep after power-up: allowed
    assert bus.prescale == 101
    bus.write_byte_data(A, reg.MODE1, reg.ALLCALL)  # wake
    with pytest.raises(DatasheetViolation, match="PRE_SCALE"):
        bus.write_byte_data(A, reg.PRE_SCALE, 50)
    assert bus.prescale == 101


def test_prescale_below_three_is_held_at_three(bus: FakePCA9685Bus) -> None:
    bus.write_byte_data(A, reg.PRE_SCALE, 1)
    assert bus.prescale == 3


def test_block_write_auto_increments_only_with_ai(bus: FakePCA9685Bus) -> None:
    base = reg.LED0_ON_L + 4 * 3
    bus.write_i2c_block_data(A, base, [1, 2, 3, 4])  # AI = 0: every byte lands on ON_L
    assert list(bus.regs[base : base + 4]) == [4, 0, 0, reg.FULL_BIT]
    bus.write_byte_data(A, reg.MODE1, reg.SLEEP | reg.AI | reg.ALLCALL)
    bus.write_i2c_block_data(A, base, [1, 2, 3, 4])
    assert list(bus.regs[base : base + 4]) == [1, 2, 3, 4]


def test_restart_needs_500_us_after_wake(bus: FakePCA9685Bus, clock) -> None:
    bus.write_byte_data(A, reg.MODE1, reg.AI | reg.ALLCALL)  # wake at t0
    clock.advance(400e-6)
    with pytest.raises(DatasheetViolation, match="500 us"):
        bus.write_byte_data(A, reg.MODE1, reg.RESTART | reg.AI | reg.ALLCALL)
    clock.advance(110e-6)
    bus.write_byte_data(A, reg.MODE1, reg.RESTART | reg.AI | reg.ALLCALL)
    assert bus.read_byte_data(A, reg.MODE1) & reg.RESTART == 0


def test_restart_together_with_sleep_is_a_violation(bus: FakePCA9685Bus) -> None:
    with pytest.raises(DatasheetViolation, match="SLEEP"):
        bus.write_byte_data(A, reg.MODE1, reg.RESTART | reg.SLEEP | reg.ALLCALL)


def test_sleep_with_active_output_sets_restart_and_holds_outputs(bus, clock) -> None:
    bus.write_byte_data(A, reg.MODE1, reg.AI | reg.ALLCALL)
    clock.advance(1e-3)
    bus.write_i2c_block_data(A, reg.LED0_ON_L, [0, 0, 0x70, 0x01])  # OFF = 368
    assert bus.pulse_us(0) == pytest.approx(368 * bus.tick_us)
    bus.write_byte_data(A, reg.MODE1, reg.SLEEP | reg.AI | reg.ALLCALL)
    assert bus.read_byte_data(A, reg.MODE1) & reg.RESTART
    assert bus.pulse_us(0) == 0.0
    bus.write_byte_data(A, reg.MODE1, reg.AI | reg.ALLCALL)  # wake: held until RESTART
    clock.advance(1e-3)
    assert bus.read_byte_data(A, reg.MODE1) & reg.RESTART
    assert bus.pulse_us(0) == 0.0
    bus.write_byte_data(A, reg.MODE1, reg.RESTART | reg.AI | reg.ALLCALL)
    assert bus.pulse_us(0) == pytest.approx(368 * bus.tick_us)


def test_general_call_reset_restores_power_up_state(bus: FakePCA9685Bus, clock) -> None:
    bus.write_byte_data(A, reg.MODE1, reg.SLEEP | reg.AI | reg.ALLCALL)
    bus.write_byte_data(A, reg.PRE_SCALE, 101)
    bus.write_byte_data(A, reg.MODE2, reg.INVRT)
    bus.write_i2c_block_data(A, reg.LED0_ON_L, [0, 0, 100, 0])
    bus.write_byte(0x00, 0x06)
    fresh = FakePCA9685Bus(clock=clock)
    assert bytes(bus.regs) == bytes(fresh.regs)


def test_all_led_registers_load_every_channel_and_read_zero(bus, clock) -> None:
    bus.write_byte_data(A, reg.MODE1, reg.SLEEP | reg.AI | reg.ALLCALL)
    bus.write_i2c_block_data(A, reg.ALL_LED_ON_L, [0, 0, 0x00, 0x08])  # OFF = 2048
    assert [bus.counts(ch)[1] for ch in range(16)] == [2048] * 16
    assert bus.read_byte_data(A, reg.ALL_LED_ON_L + 2) == 0


def test_addresses_reserved_registers_and_all_call(bus: FakePCA9685Bus) -> None:
    with pytest.raises(OSError) as info:
        bus.read_byte_data(0x41, reg.MODE1)
    assert info.value.errno == errno.EREMOTEIO
    with pytest.raises(DatasheetViolation, match="reserved"):
        bus.write_byte_data(A, 0x50, 1)
    bus.write_byte_data(0x70, reg.MODE2, reg.OUTDRV | reg.INVRT)  # all-call answers writes
    assert bus.read_byte_data(A, reg.MODE2) == reg.OUTDRV | reg.INVRT
    with pytest.raises(DatasheetViolation, match="write-only"):
        bus.read_byte_data(0x70, reg.MODE1)
    bus.write_byte_data(A, reg.MODE1, reg.SLEEP)  # ALLCALL off: 0x70 no longer answers
    with pytest.raises(OSError):
        bus.write_byte_data(0x70, reg.MODE2, 0)


def test_injected_failures_and_brown_out(bus: FakePCA9685Bus) -> None:
    bus.fail_next(2)
    for _ in range(2):
        with pytest.raises(OSError) as info:
            bus.read_byte_data(A, reg.MODE1)
        assert info.value.errno == 121
    assert bus.read_byte_data(A, reg.MODE1) == 0x11
    bus.write_byte_data(A, reg.MODE1, reg.AI | reg.ALLCALL)
    bus.power_off()
    with pytest.raises(OSError):
        bus.read_byte_data(A, reg.MODE1)
    bus.power_on()
    assert bus.read_byte_data(A, reg.MODE1) == 0x11  # the brown-out reset the chip
