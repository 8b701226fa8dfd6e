"""Calibrators: one module per method, plus the shared interface (base.py).

Each module exposes NAME, SUMMARY, ASSUMPTIONS, OPTIONS and ``calibrate(obs, **options) ->
base.Calibration``. ``get(name)`` imports one lazily; ``available()`` lists them in a stable order.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

# name -> module; the order is the order tables list them in.
REGISTRY = {
    "zhang": "methods.zhang",
    "li_efl": "methods.li_efl",
    "bashar_linear": "methods.bashar_linear",
    "sun_ga": "methods.sun_ga",
    "liu_4d": "methods.liu_4d",
    "refractive_ba": "methods.refractive_ba",
    "aquacal": "methods.aquacal",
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


def get(name: str) -> ModuleType:
    if name not in REGISTRY or name not in available():
        raise KeyError(f"unknown method {name!r}; methods: {', '.join(available())}")
    return importlib.import_module(REGISTRY[name])
