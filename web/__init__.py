"""The dashboard's static files, shipped as package data (``index.html``, ``app.js``,
``drive.js``, ``style.css``) so that a wheel serves the same dashboard as a checkout.
:func:`web_dir` finds them with :mod:`importlib.resources` and refuses when an install lacks
them."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from common.errors import PicarSlamError

INDEX = "index.html"
# every file index.html loads (a test keeps them equal)
FILES = (INDEX, "app.js", "drive.js", "style.css")


class WebFilesMissingError(PicarSlamError, RuntimeError):
    """The installed package has no dashboard files (a broken or partial install)."""


def web_dir() -> Path:
    """The folder holding :data:`FILES`; raises :class:`WebFilesMissingError` naming what is
    missing and how to mend it."""
    root = files(__name__)
    if not isinstance(root, Path):
        raise WebFilesMissingError(
            f"the dashboard's files are inside an archive ({root}); install picar-slam "
            "unpacked (pip install picar-slam) so they can be served"
        )
    missing = [name for name in FILES if not (root / name).is_file()]
    if missing:
        raise WebFilesMissingError(
            f"the dashboard's files {', '.join(missing)} are missing from {root}: the install "
            "is incomplete. Reinstall picar-slam (pip install --force-reinstall picar-slam, "
            "or pip install -e . in a checkout)"
        )
    return root
