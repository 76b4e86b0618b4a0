"""A tiny output-pin interface for the motor direction lines, and two implementations:

- :class:`GpiodPins`: libgpiod v2 Python bindings (``gpiod`` >= 2.1, the optional extra ``pi``),
  which work on the Raspberry Pi 3, 4 and 5 (RPi.GPIO, used by the vendor, does not run on a Pi 5);
- :class:`FakePins`: records every level it is given, for the tests.

Line numbers are BCM GPIO numbers, which are the line offsets on the header's GPIO chip. That chip
is ``gpiochip0`` on the Pi 3 and 4, and on the Pi 5 from kernel 6.6.45 on; a Pi 5 with an older
kernel calls it ``gpiochip4`` (set ``gpio.chip`` in the car config).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any, Protocol, runtime_checkable

from common.errors import PicarSlamError

log = logging.getLogger(__name__)


@runtime_checkable
class OutputPins(Protocol):
    """Output lines that can be driven high (True) or low (False)."""

    def set(self, line: int, value: bool) -> None: ...

    def get(self, line: int) -> bool:
        """The level last written."""
        ...

    def close(self) -> None: ...


class PinsUnavailableError(PicarSlamError, RuntimeError):
    """The GPIO library or chip is missing; the message says what to do."""


def chip_path(chip: str) -> str:
    return chip if chip.startswith("/") else f"/dev/{chip}"


class GpiodPins:
    """Output lines on one GPIO chip through libgpiod v2, requested on first use, all low."""

    def __init__(
        self, lines: Iterable[int], chip: str = "gpiochip0", consumer: str = "picar-slam"
    ) -> None:
        self.lines = tuple(int(x) for x in lines)
        self.chip = chip
        self.consumer = consumer
        self._request: Any = None
        self._levels = dict.fromkeys(self.lines, False)

    def _open(self) -> Any:
        if self._request is not None:
            return self._request
        try:
            import gpiod
            from gpiod.line import Direction, Value
        except ImportError as exc:
            raise PinsUnavailableError(
                "the gpiod package (libgpiod v2 Python bindings) is missing: install the 'pi' "
                "extra, e.g. pip install 'picar-slam[pi]' (or pip install 'gpiod>=2.1')"
            ) from exc
        path = chip_path(self.chip)
        settings = gpiod.LineSettings(direction=Direction.OUTPUT, output_value=Value.INACTIVE)
        try:
            self._request = gpiod.request_lines(
                path, consumer=self.consumer, config={self.lines: settings}
            )
        except FileNotFoundError as exc:
            raise PinsUnavailableError(
                f"GPIO chip {path} does not exist: on a Raspberry Pi 5 with a kernel older than "
                '6.6.45 the header is gpiochip4 (set gpio.chip = "gpiochip4" in the car config); '
                "ls /dev/gpiochip* lists the chips"
            ) from exc
        except PermissionError as exc:
            raise PinsUnavailableError(
                f"no permission to open {path}: add your user to the 'gpio' group"
            ) from exc
        except OSError as exc:
            raise PinsUnavailableError(
                f"cannot request GPIO lines {self.lines} on {path} ({exc}): another program "
                "(the vendor's server, pigpiod) may hold them; `gpioinfo` shows who"
            ) from exc
        return self._request

    def set(self, line: int, value: bool) -> None:
        if line not in self._levels:
            raise ValueError(f"GPIO line {line} was not requested (lines: {self.lines})")
        request = self._open()
        from gpiod.line import Value

        request.set_value(line, Value.ACTIVE if value else Value.INACTIVE)
        self._levels[line] = bool(value)

    def get(self, line: int) -> bool:
        return self._levels[line]

    def close(self) -> None:
        if self._request is not None:
            try:
                self._request.release()
            finally:
                self._request = None


class FakePins:
    """Output lines in memory; ``history`` is every (line, level) written, in order."""

    def __init__(self, lines: Iterable[int]) -> None:
        self.levels = dict.fromkeys((int(x) for x in lines), False)
        self.history: list[tuple[int, bool]] = []
        self.closed = False
        self.fail_with: Exception | None = None

    def set(self, line: int, value: bool) -> None:
        if self.closed:
            raise ValueError("pins are closed")
        if line not in self.levels:
            raise ValueError(f"GPIO line {line} was not requested (lines: {tuple(self.levels)})")
        if self.fail_with is not None:
            raise self.fail_with
        self.levels[line] = bool(value)
        self.history.append((line, bool(value)))

    def get(self, line: int) -> bool:
        return self.levels[line]

    def close(self) -> None:
        self.closed = True
