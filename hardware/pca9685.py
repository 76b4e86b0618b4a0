"""PCA9685 16-channel PWM driver (NXP datasheet Rev. 4) over a :class:`hardware.bus.I2CBus`.

Init sequence (:meth:`PCA9685.init`):

1. optional software reset: byte 0x06 to the general-call address 0x00 (power-up state:
   SLEEP=1, ALLCALL=1, AI=0, every channel full-off);
2. MODE2 = OUTDRV (totem-pole outputs, what the servos and the TB6612 inputs need);
3. MODE1 = SLEEP | AI | ALLCALL (auto-increment on, still asleep);
4. PRE_SCALE = round(osc / (4096 f)) - 1 - written only while asleep, as the datasheet demands;
5. every channel full-off (one block write to ALL_LED_ON_L..ALL_LED_OFF_H);
6. MODE1 = AI | ALLCALL (wake), wait at least 500 us for the oscillator, then set RESTART.

Each channel is then written with ONE four-byte block write (ON_L, ON_H, OFF_L, OFF_H) with
ON = 0 and OFF = ticks, which auto-increment makes a single I2C transaction.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from hardware.bus import I2CBus

log = logging.getLogger(__name__)

# Registers
MODE1 = 0x00
MODE2 = 0x01
LED0_ON_L = 0x06
ALL_LED_ON_L = 0xFA
PRE_SCALE = 0xFE

# MODE1 bits
RESTART = 0x80
EXTCLK = 0x40
AI = 0x20
SLEEP = 0x10
ALLCALL = 0x01
# MODE2 bits
INVRT = 0x10
OUTDRV = 0x04
# Bit 4 of ON_H / OFF_H
FULL_BIT = 0x10

GENERAL_CALL_ADDRESS = 0x00
SWRST_BYTE = 0x06
OSCILLATOR_HZ = 25_000_000.0
OSC_STABILISE_S = 500e-6
PRESCALE_MIN = 3
PRESCALE_MAX = 255
N_CHANNELS = 16
MAX_TICKS = 4095


def channel_register(channel: int) -> int:
    """Address of LEDn_ON_L."""
    check_channel(channel)
    return LED0_ON_L + 4 * channel


def check_channel(channel: int) -> None:
    if not isinstance(channel, int) or not 0 <= channel < N_CHANNELS:
        raise ValueError(f"PCA9685 channel must be an integer 0..15, not {channel!r}")


def prescale_for(frequency_hz: float, oscillator_hz: float = OSCILLATOR_HZ) -> int:
    """``round(osc / (4096 f)) - 1``; ValueError outside the chip's 3..255."""
    if not frequency_hz > 0:
        raise ValueError(f"PWM frequency must be positive, not {frequency_hz!r}")
    prescale = round(oscillator_hz / (4096.0 * frequency_hz)) - 1
    if not PRESCALE_MIN <= prescale <= PRESCALE_MAX:
        lo = oscillator_hz / (4096.0 * (PRESCALE_MAX + 1.5))
        hi = oscillator_hz / (4096.0 * (PRESCALE_MIN + 0.5))
        raise ValueError(
            f"PWM frequency {frequency_hz} Hz needs prescale {prescale}, outside the PCA9685's "
            f"{PRESCALE_MIN}..{PRESCALE_MAX}: choose a frequency between {lo:.0f} and {hi:.0f} Hz"
        )
    return prescale


def actual_frequency(prescale: int, oscillator_hz: float = OSCILLATOR_HZ) -> float:
    return oscillator_hz / (4096.0 * (prescale + 1))


def tick_us(prescale: int, oscillator_hz: float = OSCILLATOR_HZ) -> float:
    """Length of one of the 4096 counter ticks in microseconds."""
    return (prescale + 1) / oscillator_hz * 1e6


class PCA9685:
    """One PCA9685 at ``address``. Raises ``OSError`` from the bus unchanged (the car layer
    turns them into faults with a diagnosis)."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = 0x40,
        *,
        frequency_hz: float = 60.0,
        oscillator_hz: float = OSCILLATOR_HZ,
        software_reset: bool = True,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus = bus
        self.address = address
        self.oscillator_hz = float(oscillator_hz)
        self.software_reset = software_reset
        self._sleep = sleep
        self.prescale = prescale_for(frequency_hz, self.oscillator_hz)
        self.initialised = False

    @property
    def frequency_hz(self) -> float:
        """The real output frequency (60 Hz asks for prescale 101, giving 59.84 Hz)."""
        return actual_frequency(self.prescale, self.oscillator_hz)

    @property
    def tick_us(self) -> float:
        """Length of one of the 4096 counter ticks in microseconds."""
        return tick_us(self.prescale, self.oscillator_hz)

    def us_to_ticks(self, pulse_us: float) -> int:
        return max(0, min(MAX_TICKS, round(pulse_us / self.tick_us)))

    # -- init ---------------------------------------------------------------------------------
    def init(self) -> None:
        """The full init sequence (see the module docstring)."""
        if self.software_reset:
            self.bus.write_byte(GENERAL_CALL_ADDRESS, SWRST_BYTE)
        self.bus.write_byte_data(self.address, MODE2, OUTDRV)
        self._program_prescale()
        self.initialised = True
        log.debug(
            "PCA9685 at 0x%02x: prescale %d (%.2f Hz)",
            self.address,
            self.prescale,
            self.frequency_hz,
        )

    def set_frequency(self, frequency_hz: float) -> None:
        """Change the PWM frequency: sleep, write PRE_SCALE, wake, wait, RESTART."""
        self.prescale = prescale_for(frequency_hz, self.oscillator_hz)
        self._program_prescale(all_off=False)

    def _program_prescale(self, *, all_off: bool = True) -> None:
        self.bus.write_byte_data(self.address, MODE1, SLEEP | AI | ALLCALL)
        self.bus.write_byte_data(self.address, PRE_SCALE, self.prescale)
        if all_off:
            self.bus.write_i2c_block_data(self.address, ALL_LED_ON_L, [0, 0, 0, FULL_BIT])
        self.bus.write_byte_data(self.address, MODE1, AI | ALLCALL)
        self._sleep(2 * OSC_STABILISE_S)
        self.bus.write_byte_data(self.address, MODE1, RESTART | AI | ALLCALL)

    def is_awake(self) -> bool:
        """Reads MODE1: False when the chip is asleep (e.g. it was reset by a brown-out)."""
        return not self.bus.read_byte_data(self.address, MODE1) & SLEEP

    def ensure_running(self) -> bool:
        """Re-run :meth:`init` when the chip has lost its state; True when it had to."""
        mode1 = self.bus.read_byte_data(self.address, MODE1)
        prescale = self.bus.read_byte_data(self.address, PRE_SCALE)
        if mode1 & SLEEP or not mode1 & AI or prescale != self.prescale:
            log.warning(
                "PCA9685 at 0x%02x lost its settings (MODE1=0x%02x, PRE_SCALE=%d): re-initialising",
                self.address,
                mode1,
                prescale,
            )
            self.init()
            return True
        return False

    # -- outputs ------------------------------------------------------------------------------
    def set_ticks(self, channel: int, off_ticks: int) -> None:
        """ON = 0, OFF = ``off_ticks`` (0..4095) in one block write; 0 is written as full-off."""
        if not 0 <= off_ticks <= MAX_TICKS:
            raise ValueError(f"PWM ticks must be 0..{MAX_TICKS}, not {off_ticks}")
        if off_ticks == 0:
            self.channel_off(channel)
            return
        data = [0, 0, off_ticks & 0xFF, (off_ticks >> 8) & 0x0F]
        self.bus.write_i2c_block_data(self.address, channel_register(channel), data)

    def set_pulse_us(self, channel: int, pulse_us: float) -> int:
        """High time in microseconds; returns the ticks written."""
        ticks = self.us_to_ticks(pulse_us)
        self.set_ticks(channel, ticks)
        return ticks

    def channel_off(self, channel: int) -> None:
        """Full-off bit (OFF_H bit 4): the output is low regardless of ON/OFF counts."""
        self.bus.write_i2c_block_data(self.address, channel_register(channel), [0, 0, 0, FULL_BIT])

    def all_off(self) -> None:
        """Every channel full-off in one transaction (ALL_LED registers)."""
        self.bus.write_i2c_block_data(self.address, ALL_LED_ON_L, [0, 0, 0, FULL_BIT])

    def read_channel(self, channel: int) -> tuple[int, int]:
        """(ON, OFF) counts including the full bits, read back register by register."""
        reg = channel_register(channel)
        b = [self.bus.read_byte_data(self.address, reg + i) for i in range(4)]
        return b[0] | b[1] << 8, b[2] | b[3] << 8
