"""Console logging of the study modules: one ``[tag] message`` line per event on stderr."""

from __future__ import annotations

import logging
import sys


def module_logger(name: str, tag: str, propagate: bool = False) -> logging.Logger:
    """A logger that prints ``[tag] message`` unless the application configured logging itself.

    By default it does not propagate, so a root handler configured later does not print each
    line twice; ``propagate=True`` keeps the records visible to root handlers (pytest's caplog).
    """
    log = logging.getLogger(name)
    if not log.handlers and not logging.getLogger().handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(f"[{tag}] %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = propagate
    return log
