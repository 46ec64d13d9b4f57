"""Extensions installed as packages: the entry point groups that tchi-web loads on first use.

A package adds a device transport, a scene object type or a GUI panel by naming, in its own
metadata, a module that registers it on import (``[project.entry-points."tchi_web.devices"]``,
``"tchi_web.objects"`` or ``"tchi_web.panels"``). The registries call `load_entry_points` before
they answer, so an installed extension works from ``tchi-web serve`` as from Python.
"""

from __future__ import annotations

import importlib.metadata
from typing import Any

from tchi_web.core.errors import TchiError

__all__ = ["ENTRY_POINT_GROUPS", "load_entry_points"]

ENTRY_POINT_GROUPS = ("tchi_web.devices", "tchi_web.objects", "tchi_web.panels")
_LOADED: dict[str, list[Any]] = {}


def load_entry_points(group: str) -> list[Any]:
    """Import every entry point of ``group`` once; returns what each one names (a module, or an
    object such as a panel class), in the order of the installed packages.

    Raises:
        TchiError: an entry point that does not import, naming it and its package.
    """
    if group not in ENTRY_POINT_GROUPS:
        raise TchiError(f"entry point group must be one of {', '.join(ENTRY_POINT_GROUPS)}")
    if group not in _LOADED:
        loaded = []
        for point in importlib.metadata.entry_points(group=group):
            try:
                loaded.append(point.load())
            except Exception as exc:  # a broken extension is named, not a traceback
                where = point.dist.name if point.dist is not None else "an installed package"
                raise TchiError(
                    f"extension {point.name!r} ({point.value}, from {where}) in {group} "
                    f"failed to load: {type(exc).__name__}: {exc}"
                ) from None
        _LOADED[group] = loaded
    return _LOADED[group]
