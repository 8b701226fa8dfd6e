"""Calibrators: one module per method, plus the shared interface (base.py).

Each module exposes NAME, SUMMARY, ASSUMPTIONS, OPTIONS and ``calibrate(obs, **options) ->
base.Calibration``. ``get(name)`` imports one lazily; ``available()`` lists them in a stable order.
"""

from __future__ import annotations

if __name__ != "uwbench.methods":  # the folder imported by its own name (a checkout on sys.path): two copies of every class
    raise ImportError(f"{__name__} is uwbench's methods room: import uwbench.methods (pip install -e . from the checkout)")

import importlib
import importlib.util
from types import ModuleType

from uwbench.core.errors import UsageError

# name -> module; the order is the order tables list them in.
REGISTRY = {
    "zhang": "uwbench.methods.zhang",
    "lavest": "uwbench.methods.lavest",
    "li_efl": "uwbench.methods.li_efl",
    "bashar_linear": "uwbench.methods.bashar_linear",
    "sun_ga": "uwbench.methods.sun_ga",
    "liu_4d": "uwbench.methods.liu_4d",
    "refractive_ba": "uwbench.methods.refractive_ba",
    "aquacal": "uwbench.methods.aquacal",
}
# Methods that wrap an optional package (an extra of pyproject.toml): method -> the package.
# Kept here, not read from the module, so that listing the methods imports none of them.
REQUIRES = {"aquacal": "aquacal"}


def available() -> list[str]:
    """Names of the methods whose modules, and the optional packages they wrap, exist in this installation."""
    out = []
    for name, mod in REGISTRY.items():
        if importlib.util.find_spec(mod) is not None and (name not in REQUIRES or importlib.util.find_spec(REQUIRES[name]) is not None):
            out.append(name)
    return out


class UnknownMethodError(UsageError, KeyError):
    """A method name that is not installed here (a KeyError too, for callers that look names up)."""

    def __str__(self) -> str:  # KeyError's own quotes the message
        return str(self.args[0])


def get(name: str) -> ModuleType:
    if name not in REGISTRY or name not in available():
        raise UnknownMethodError(f"unknown method {name!r}; methods: {', '.join(available())}")
    return importlib.import_module(REGISTRY[name])
