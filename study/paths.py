"""Where things live: robot configs, the shared asset folder, the motion corpus, results.

Robot configs (``<name>.toml``) are found, in order, in ``--robots DIR`` (``study robots``),
the folders of ``ANY2ANY_ROBOTS`` (one folder, or several joined by ``os.pathsep``),
then the project's ``robots/``; the first folder holding ``<name>.toml`` wins.

Assets (the upstream MJCF named by a config's ``mjcf``) are found, in order, from an
explicit argument (``--assets``), the ``ANY2ANY_ASSETS`` environment variable,
``../shared/robots`` beside the project, the ``mujoco_menagerie`` package, then the
folder of the config that names them. An absolute ``mjcf`` path is used as it is.
Motions likewise from ``--motions``, ``ANY2ANY_MOTIONS``, then ``../shared/motions``.
When none exists the harness runs on its embedded defaults (built-in models,
synthetic motions).
"""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
ROBOT_CONFIG_DIR = PROJECT_ROOT / "robots"
SWEEPS_DIR = PROJECT_ROOT / "sweeps"  # the sweep files (TOML grids)
RESULTS_DIR = Path(os.environ.get("ANY2ANY_RESULTS", PROJECT_ROOT / "results"))
SHARED_DIR = PROJECT_ROOT.parent / "shared"
ROBOTS_ENV = "ANY2ANY_ROBOTS"


class AssetError(FileNotFoundError):
    """A required file or folder is missing; the message names it and how to provide it."""


def robot_config_dirs() -> list[tuple[str, Path]]:
    """The robot config folders in search order, each with where it came from.

    A folder named in ``ANY2ANY_ROBOTS`` that does not exist is an error, not a fallthrough.
    """
    out: list[tuple[str, Path]] = []
    for part in (os.environ.get(ROBOTS_ENV) or "").split(os.pathsep):
        if not part:
            continue
        p = Path(part).expanduser()
        if not p.is_dir():
            raise AssetError(f"{ROBOTS_ENV}={part}: no such directory; valid: a folder of <name>.toml robot configs")
        out.append((ROBOTS_ENV, p))
    out.append(("robots/", ROBOT_CONFIG_DIR))
    return out


def use_robot_dir(folder: str | os.PathLike) -> None:
    """Search ``folder`` for robot configs first (``--robots DIR``), in this process and its children.

    It goes to the front of ``ANY2ANY_ROBOTS``, so subprocesses (sweep workers) see it too.
    """
    p = Path(folder).expanduser()
    if not p.is_dir():
        raise AssetError(f"--robots {folder}: no such directory; valid: a folder of <name>.toml robot configs")
    rest = os.environ.get(ROBOTS_ENV)
    os.environ[ROBOTS_ENV] = os.pathsep.join([str(p.resolve())] + ([rest] if rest else []))


def _menagerie_dir() -> Path | None:
    try:
        import mujoco_menagerie  # type: ignore

        return Path(mujoco_menagerie.__file__).resolve().parent
    except Exception:
        return None


def asset_candidates(assets: str | os.PathLike | None = None) -> list[tuple[str, Path]]:
    """The asset folders in search order, each with where it came from (the config folder aside)."""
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


def check_asset_dirs(assets: str | os.PathLike | None = None) -> None:
    """Raise if an asset folder the user named (``--assets``, ``ANY2ANY_ASSETS``) does not exist."""
    if assets is not None and not Path(assets).is_dir():
        raise AssetError(f"--assets {assets}: no such directory")
    env = os.environ.get("ANY2ANY_ASSETS")
    if env and assets is None and not Path(env).is_dir():
        raise AssetError(f"ANY2ANY_ASSETS={env}: no such directory")


def asset_dirs_present(assets: str | os.PathLike | None = None) -> list[tuple[str, Path]]:
    """The asset folders of ``asset_candidates`` that exist."""
    return [(o, p) for o, p in asset_candidates(assets) if p.is_dir()]


def find_asset(relpath: str, assets: str | os.PathLike | None = None,
               near: str | os.PathLike | None = None) -> Path:
    """Resolve ``relpath`` (e.g. ``menagerie/unitree_g1/g1_mjx.xml``) against the asset folders.

    ``near`` (the folder of the config naming the file) is searched last. An explicit
    ``assets`` folder that does not exist is an error, not a fallthrough.
    """
    check_asset_dirs(assets)
    if Path(relpath).expanduser().is_absolute():
        p = Path(relpath).expanduser()
        if p.is_file():
            return p
        raise AssetError(f"robot asset {relpath!r}: no such file")
    tried = []
    cands = asset_candidates(assets) + ([("config folder", Path(near))] if near is not None else [])
    for origin, base in cands:
        for cand in (base / relpath, base / relpath.split("/", 1)[-1]):
            if cand.is_file():
                return cand
        tried.append(f"{origin} ({base})")
    raise AssetError(f"robot asset {relpath!r} not found in: " + "; ".join(tried)
                     + "; point at the folder with --assets DIR or ANY2ANY_ASSETS=DIR")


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
