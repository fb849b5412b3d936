"""Silence MJX's notices about the optional Warp backend.

``mujoco.mjx`` imports ``mujoco.mjx.warp``, which prints ``Failed to import warp: ...`` and
``Failed to import mujoco_warp: ...`` (with ``print``, on stdout) whenever the optional ``warp``
package is absent. This harness runs MJX's JAX implementation only, so every command and
library import would open with those two lines. ``install()`` (called by ``study/__init__.py``,
so it covers ``study ...``, ``python -m study ...`` and ``import study.rl.env``) adds an import hook
that drops exactly those two lines while ``mujoco.mjx.warp`` is first imported; anything else it
prints still reaches stdout. Nothing is imported early: the hook waits for the first import.

Environment: ``MJX_WARP=1`` (or any value but ``0``/empty) leaves the messages alone, for
whoever sets up the Warp backend and wants to see why it does not load.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import os
import sys

TARGET = "mujoco.mjx.warp"
PREFIXES = ("Failed to import warp:", "Failed to import mujoco_warp:")
ENV = "MJX_WARP"


def wanted() -> bool:
    """True when the Warp messages should be shown (``MJX_WARP`` set to anything but 0 or empty)."""
    return os.environ.get(ENV, "").strip() not in ("", "0")


@contextlib.contextmanager
def warp_notices_dropped():
    """Capture stdout; on exit write it back without the Warp import notices."""
    real, buf = sys.stdout, io.StringIO()
    sys.stdout = buf
    try:
        yield
    finally:
        sys.stdout = real
        kept = [ln for ln in buf.getvalue().splitlines(keepends=True) if not ln.startswith(PREFIXES)]
        if kept:
            real.write("".join(kept))


class _Finder(importlib.abc.MetaPathFinder):
    """Finds ``mujoco.mjx.warp`` like the regular finders do and runs its module code quietly."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname != TARGET:
            return None
        uninstall()  # once is enough; also keeps find_spec below from finding this finder
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def quiet_exec(module):
            with warp_notices_dropped():
                exec_module(module)

        spec.loader.exec_module = quiet_exec
        return spec


_FINDER = _Finder()


def install() -> None:
    """Add the hook (unless ``MJX_WARP`` asks for the messages or the module is already imported)."""
    if wanted() or TARGET in sys.modules or _FINDER in sys.meta_path:
        return
    sys.meta_path.insert(0, _FINDER)


def uninstall() -> None:
    while _FINDER in sys.meta_path:
        sys.meta_path.remove(_FINDER)
