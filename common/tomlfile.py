"""Reading a TOML config file, every way it can fail being one :class:`ConfigError` line."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from common.config import ConfigError


def read_toml(path: Path, missing_hint: str = "") -> dict[str, Any]:
    """The parsed file. Unreadable, not UTF-8, not TOML or nested absurdly deep: a
    :class:`ConfigError` whose message starts with the path; ``missing_hint`` follows "it does
    not exist" when there is no file (what to run, or what to leave out)."""
    source = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        hint = f"; {missing_hint}" if missing_hint else ""
        raise ConfigError(
            None, f"cannot read config file: it does not exist{hint}", source
        ) from None
    except OSError as exc:
        raise ConfigError(None, f"cannot read config file: {exc.strerror or exc}", source) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            None,
            f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at line {line}); save the file as UTF-8",
            source,
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(None, f"not valid TOML: {exc}", source) from None
    except RecursionError:
        raise ConfigError(
            None,
            "nested too deeply to read (arrays or tables inside one another thousands of "
            "levels deep); a config file needs at most a few levels",
            source,
        ) from None
