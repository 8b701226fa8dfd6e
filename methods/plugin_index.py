"""The installed method plugins, as their distributions' metadata declares them: nothing is imported.

A distribution registers a calibrator with an entry point ``NAME = package.module`` in the group
``uwbench.methods`` (docs/plugins.md). :func:`entry_points` lists them, after the built-ins and never
shadowing one; :func:`is_spec` tells a ``package.module[:callable]`` spec from a method name.
methods.plugins imports and wraps one when it is asked for.
"""

from __future__ import annotations

import functools
import logging
import re
from dataclasses import dataclass

from uwbench.core.errors import UsageError

log = logging.getLogger("uwbench.methods")

GROUP = "uwbench.methods"
# An entry point's name is used as a method name on the command line and in file names.
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*")
_DOTTED = r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*"
SPEC = re.compile(rf"({_DOTTED})(?::({_DOTTED}))?")  # package.module, and :callable (attributes dotted)


class PluginError(UsageError):
    """A plugin that cannot be used: it does not import, lacks what a method defines, or its calibrate raised."""


@dataclass(frozen=True)
class EntryPointPlugin:
    """An installed plugin, as its distribution's metadata declares it (nothing imported)."""

    name: str
    value: str  # package.module (or package.module:callable)
    distribution: str
    version: str

    @property
    def origin(self) -> str:
        return f"entry point {self.name} = {self.value} of distribution {self.distribution} {self.version}"


def is_spec(name: str) -> bool:
    """Whether ``name`` reads as a spec, ``package.module:callable`` or a dotted ``package.module``
    (a method name has neither a dot nor a colon)."""
    return ("." in name or ":" in name) and SPEC.fullmatch(name) is not None


@functools.lru_cache(maxsize=1)
def entry_points(builtin: tuple[str, ...]) -> dict[str, EntryPointPlugin]:
    """{name: plugin} of the group's entry points, in discovery order, without importing them.

    A name equal to a built-in's (``builtin``), one that is not a valid method name, or one a second
    distribution declares again is left out with a one-line warning; the built-in (or the first) wins.
    """
    from importlib import metadata  # here: importing it costs every command ~80 ms

    out: dict[str, EntryPointPlugin] = {}
    for ep in metadata.entry_points(group=GROUP):
        dist = getattr(ep, "dist", None)
        plugin = EntryPointPlugin(ep.name, ep.value, dist.name if dist is not None else "?", dist.version if dist is not None else "?")
        if ep.name in builtin:
            log.warning("method plugin %s refused: its name is a built-in method's (the built-in is used); %s should "
                        "register it under another name", plugin.origin, plugin.distribution)
        elif not _NAME.fullmatch(ep.name):
            log.warning("method plugin %s refused: a method name is letters, digits, '_' and '-', starting with a letter",
                        plugin.origin)
        elif not is_spec(ep.value) and not _NAME.fullmatch(ep.value):
            log.warning("method plugin %s refused: its value must be package.module (or package.module:callable)", plugin.origin)
        elif ep.name in out:
            if out[ep.name].value != ep.value or out[ep.name].distribution != plugin.distribution:
                log.warning("method plugin %s refused: %s already registers %s (%s is used)", plugin.origin,
                            out[ep.name].distribution, ep.name, out[ep.name].value)
        else:
            out[ep.name] = plugin
    return out
