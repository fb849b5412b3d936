"""Shared test helpers.

Tests marked ``shared`` need the real upstream robot files (``../shared/robots`` beside the
project, or a folder named by ``ANY2ANY_ASSETS``). Without them they are skipped with a
reason that says where the files were looked for; the built-in toy robots still run.
"""

from __future__ import annotations

import pytest

from study import paths

SHARED_REASON = (f"needs the real robot files: {paths.SHARED_DIR / 'robots'} is absent and ANY2ANY_ASSETS is unset")


def shared_available() -> bool:
    return paths.have_shared_robots()


def pytest_collection_modifyitems(config, items):
    if shared_available():
        return
    skip = pytest.mark.skip(reason=SHARED_REASON)
    for item in items:
        if "shared" in item.keywords:
            item.add_marker(skip)
