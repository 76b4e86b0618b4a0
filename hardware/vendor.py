"""Import the calibration file of SunFounder's own software (``picar/config``), so an owner
keeps their calibration.

The file is plain ``key = value`` lines (``#`` comments, blank lines between). Keys used:
``turning_offset``, ``pan_offset``, ``tilt_offset`` - integer PWM ticks at 60 Hz added after the
angle-to-tick conversion, turned into degrees with
:func:`hardware.servo.vendor_ticks_to_degrees` (one tick = 4.08 us = 0.408 deg) - and
``forward_A``, ``forward_B`` (0/1: the direction-pin level that drives motor A / B forward).
Other keys are ignored.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from hardware.config import CarConfig, ConfigError
from hardware.servo import vendor_ticks_to_degrees

log = logging.getLogger(__name__)

OFFSET_KEYS = ("turning_offset", "pan_offset", "tilt_offset")
FORWARD_KEYS = ("forward_A", "forward_B")


@dataclass(frozen=True)
class VendorCalibration:
    turning_offset: int = 0
    pan_offset: int = 0
    tilt_offset: int = 0
    forward_A: int = 1  # noqa: N815 - the vendor's key names
    forward_B: int = 1  # noqa: N815


def parse_vendor_config(text: str, source: str = "vendor config") -> VendorCalibration:
    values: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line:
            raise ConfigError(f"line {number}", f"expected `key = value`, got {raw!r}", source)
        key, value = (part.strip() for part in line.split("=", 1))
        if key not in OFFSET_KEYS + FORWARD_KEYS:
            log.debug("%s: ignoring %s", source, key)
            continue
        try:
            number_value = int(value.strip("'\""))
        except ValueError:
            raise ConfigError(key, f"{value!r} is not an integer", source) from None
        if key in FORWARD_KEYS and number_value not in (0, 1):
            raise ConfigError(key, f"{number_value}: must be 0 or 1", source)
        if key in OFFSET_KEYS and abs(vendor_ticks_to_degrees(number_value)) > 30.0:
            raise ConfigError(
                key,
                f"{number_value} ticks (= {vendor_ticks_to_degrees(number_value):.0f} deg) is "
                "not a plausible trim; re-seat the servo horn and calibrate again",
                source,
            )
        values[key] = number_value
    return VendorCalibration(**values)


def load_vendor_config(path: str | os.PathLike[str]) -> VendorCalibration:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(
            "(file)", f"cannot read {path}: {exc.strerror or exc}", str(path)
        ) from None
    return parse_vendor_config(text, str(path))


def apply_vendor_calibration(cfg: CarConfig, vendor: VendorCalibration) -> CarConfig:
    """The config with the vendor's offsets (as degrees) and motor polarity."""
    cfg = cfg.replace("steering", offset_deg=vendor_ticks_to_degrees(vendor.turning_offset))
    cfg = cfg.replace("pan", offset_deg=vendor_ticks_to_degrees(vendor.pan_offset))
    cfg = cfg.replace("tilt", offset_deg=vendor_ticks_to_degrees(vendor.tilt_offset))
    return cfg.replace(
        "motors",
        left_forward_high=bool(vendor.forward_A),
        right_forward_high=bool(vendor.forward_B),
    )
