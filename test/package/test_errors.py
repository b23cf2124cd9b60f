"""One root exception: every exception class the package defines derives from ``RellocError``."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import relloc_ros
from relloc_ros import RellocError


def _exception_classes() -> list[type]:
    found = []
    for mod in pkgutil.walk_packages(relloc_ros.__path__, "relloc_ros."):
        if mod.name.endswith("__main__"):
            continue
        module = importlib.import_module(mod.name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if issubclass(obj, BaseException) and obj.__module__ == module.__name__:
                found.append(obj)
    return found


def test_every_package_exception_is_a_relloc_error() -> None:
    classes = _exception_classes()
    names = {c.__name__ for c in classes}
    assert {"WindowError", "BagError", "SdpError", "AssemblerError", "RefineError"} <= names
    assert [c.__qualname__ for c in classes if not issubclass(c, RellocError)] == []


def test_bad_input_errors_stay_value_errors() -> None:
    from relloc_ros.core.types import WindowError
    from relloc_ros.io.assembler import AssemblerError

    assert issubclass(WindowError, ValueError) and issubclass(AssemblerError, ValueError)
