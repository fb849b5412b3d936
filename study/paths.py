"""Where things live: the shared asset folder, the motion corpus, results.

Assets are found, in order, from an explicit argument (``--assets``), the
``ANY2ANY_ASSETS`` environment variable, ``../shared/robots`` beside the project,
then the ``mujoco_menagerie`` package. Motions likewise from ``--motions``,
``ANY2ANY_MOTIONS``, then ``../shared/motions``. When none exists the harness runs
on its embedded defaults (built-in models, synthetic motions).
"""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
ROBOT_CONFIG_DIR = PROJECT_ROOT / "robots"
RESULTS_DIR = Path(os.environ.get("ANY2ANY_RESULTS", PROJECT_ROOT / "results"))
SHARED_DIR = PROJECT_ROOT.parent / "shared"


class AssetError(FileNotFoundError):
    """A required file or folder is missing; the message names it and how to provide it."""


def _menagerie_dir() -> Path | None:
    try:
        import mujoco_menagerie  # type: ignore

        return Path(mujoco_menagerie.__file__).resolve().parent
    except Exception:
        return None


def asset_candidates(assets: str | os.PathLike | None = None) -> list[tuple[str, Path]]:
    """The asset folders in search order, each with where it came from."""
    out: list[tuple[str, Path]] = []
    if assets is not None:
        out.append(("--assets", Path(assets)))
    env = os.environ.get("ANY2ANY_ASSETS")
    if env:
        out.append(("ANY2ANY_ASSETS", Path(env)))
    out.append(("../shared/robots", SHARED_DIR / "robots"))
    m = _menagerie_dir()
    if m is not None:
        out.append(("mujoco_menagerie", m))
    return out


def find_asset(relpath: str, assets: str | os.PathLike | None = None) -> Path:
    """Resolve ``relpath`` (e.g. ``menagerie/unitree_g1/g1_mjx.xml``) against the asset folders.

    An explicit ``assets`` folder that does not exist is an error, not a fallthrough.
    """
    if assets is not None and not Path(assets).is_dir():
        raise AssetError(f"--assets {assets}: no such directory")
    env = os.environ.get("ANY2ANY_ASSETS")
    if env and assets is None and not Path(env).is_dir():
        raise AssetError(f"ANY2ANY_ASSETS={env}: no such directory")
    tried = []
    for origin, base in asset_candidates(assets):
        for cand in (base / relpath, base / relpath.split("/", 1)[-1]):
            if cand.is_file():
                return cand
        tried.append(f"{origin} ({base})")
    raise AssetError(f"robot asset {relpath!r} not found in: " + "; ".join(tried))


def have_shared_robots() -> bool:
    return (SHARED_DIR / "robots").is_dir() or bool(os.environ.get("ANY2ANY_ASSETS"))


def motions_dir(motions: str | os.PathLike | None = None) -> Path | None:
    """The real motion corpus folder, or None when only synthetic motions exist."""
    for cand in (motions, os.environ.get("ANY2ANY_MOTIONS"), SHARED_DIR / "motions"):
        if cand is None:
            continue
        p = Path(cand)
        if p.is_dir():
            return p
        if cand is motions:
            raise AssetError(f"--motions {motions}: no such directory")
    return None
