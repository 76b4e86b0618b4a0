"""The project has one exception root: every exception class defined in its packages derives
from common.errors.PicarSlamError (and may derive from the builtin it refines as well)."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

from common.errors import PicarSlamError

PACKAGES = ("common", "slam", "vision", "navigation", "hardware", "server", "web")


def _modules() -> list[str]:
    names: list[str] = []
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        names.append(pkg)
        for info in pkgutil.walk_packages(mod.__path__, prefix=f"{pkg}."):
            names.append(info.name)
    return names


def _exception_classes() -> list[type[BaseException]]:
    found: list[type[BaseException]] = []
    for name in _modules():
        mod = importlib.import_module(name)
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if cls.__module__ == name and issubclass(cls, BaseException):
                found.append(cls)
    return found


def test_the_project_defines_its_errors() -> None:
    names = {c.__name__ for c in _exception_classes()}
    assert {"ConfigError", "MapFileError", "LoopFaultError", "DriveFault"} <= names


@pytest.mark.parametrize("cls", _exception_classes(), ids=lambda c: c.__qualname__)
def test_every_project_error_derives_from_the_root(cls: type[BaseException]) -> None:
    assert issubclass(cls, PicarSlamError), (
        f"{cls.__module__}.{cls.__qualname__} does not derive from PicarSlamError"
    )
