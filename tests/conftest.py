"""Shared test helpers.

Tests marked ``shared`` need the real upstream robot files (``../shared/robots`` beside the
project, or a folder named by ``ANY2ANY_ASSETS``). Without them they are skipped with a
reason that says where the files were looked for; the built-in toy robots still run.
"""

from __future__ import annotations

import os

# The tests run tiny programs whose cost is all compilation: compile them with LLVM's
# optimizations and the CPU fusion emitters off (about 3x faster to compile on 2 cores).
# Subprocesses started by tests inherit this. Set XLA_FLAGS yourself to override.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402

from study import paths

SHARED_REASON = (f"needs the real robot files: {paths.SHARED_DIR / 'robots'} is absent and ANY2ANY_ASSETS is unset")


def shared_available() -> bool:
    return paths.have_shared_robots()


# Fixtures that compile or train for minutes: under pytest-xdist (`make test` runs two workers)
# every test that uses one runs on the same worker; the costliest (smoke, results) are
# session-scoped, since a worker that runs another module's tests in between tears a module
# fixture down and builds it again (the smoke sweep ran twice: 190 s).
EXPENSIVE_FIXTURES = {"smoke", "group2", "policy_path", "results"}


# pytest-xdist 3.9 reads the groups once collection is finished; 3.8 wrote them into the test ids,
# which pytest 9.2 no longer lets a plugin change, so every group was split over the workers and the
# smoke sweep was built on both (225 s twice on a clean clone).
@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        if EXPENSIVE_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    if shared_available():
        return
    skip = pytest.mark.skip(reason=SHARED_REASON)
    for item in items:
        if "shared" in item.keywords:
            item.add_marker(skip)
