"""The one place PyBullet is imported: a clear error when it is missing, and no banner.

PyBullet's C module writes ``pybullet build time: ...`` to stderr (file descriptor 2) when it
is first imported, in the middle of a command's progress and messages.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType

from stackgrasp.errors import StackgraspError


def import_pybullet() -> ModuleType:
    """``import pybullet`` with its import-time banner silenced; raises :class:`StackgraspError`
    naming the install command when PyBullet is not installed."""
    module = sys.modules.get("pybullet")
    if module is not None:
        return module
    try:
        saved = _silence_fd(2)
    except OSError:  # no usable fd 2 (embedded interpreters): import as is
        saved = None
    try:
        import pybullet
    except ImportError as err:
        raise StackgraspError(
            "the simulation needs PyBullet, which is not installed: pip install 'stackgrasp[sim]' (or pip install pybullet)"
        ) from err
    finally:
        if saved is not None:
            _restore_fd(2, saved)
    return pybullet


def _silence_fd(fd: int) -> tuple[int, int]:
    """Point ``fd`` at the null device; returns (a copy of the old ``fd``, the null device's fd)."""
    sys.stderr.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    return saved, devnull


def _restore_fd(fd: int, saved: tuple[int, int]) -> None:
    old, devnull = saved
    os.dup2(old, fd)
    os.close(old)
    os.close(devnull)
