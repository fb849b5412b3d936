"""Robot configs (robots/*.toml): the canonical vocabulary (body and joint keys, joint groups), the
simulation settings, where configs are found and what makes one valid. No MuJoCo here: reports
and sweep plans read configs without building a model (``study.robots.model`` builds them).
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from study import paths

GROUPS = ("leg", "arm", "waist", "head")
MODELS = ("serial", "closed_chain")
DT_CONTROL = 0.02  # s, 50 Hz policy rate


# Canonical body keys shared by every robot, so motions, rewards and metrics can
# match bodies across embodiments. Each config maps them to its MJCF bodies.
BODY_KEYS = (
    "pelvis", "left_hip", "left_knee", "left_foot", "right_hip", "right_knee", "right_foot",
    "torso", "left_shoulder", "left_elbow", "left_hand", "right_shoulder", "right_elbow", "right_hand",
)


# Canonical joint names: the keys of a config's [joints] (serial joints; a closed chain's
# motors take free names and are matched to these through [[closed_chain]]). Joints are
# matched across robots by equal names, so a name outside this list has no counterpart on
# another robot and ``study align`` drops it. ``study robots vocab`` prints both lists.
JOINT_KEYS = tuple(
    f"{side}_{j}" for side in ("left", "right")
    for j in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
) + ("waist_yaw", "waist_roll", "waist_pitch", "head_yaw", "head_pitch") + tuple(
    f"{side}_{j}" for side in ("left", "right")
    for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
)


class ConfigError(ValueError):
    """A robot config or model disagrees with itself or its MJCF; the message names file and field."""


@dataclass(frozen=True)
class Physics:
    """Simulation settings of the built model; they move the throughput by 30 % or more."""

    timestep: float = 0.005  # s
    substeps: int = 4  # physics steps per 50 Hz control step
    integrator: str = "euler"  # euler | implicitfast
    iterations: int = 3
    ls_iterations: int = 5
    friction: float = 1.0
    sphere_radius: float = 0.01  # m, foot contact spheres
    # Floor contacts beyond the feet: (canonical body, sphere radius in m) at the body's origin, so
    # knees, elbows, hands and pelvis cannot pass through the floor. () = feet only.
    body_contacts: tuple = (("pelvis", 0.08), ("left_knee", 0.05), ("right_knee", 0.05), ("left_elbow", 0.04),
                            ("right_elbow", 0.04), ("left_hand", 0.04), ("right_hand", 0.04))

    def __post_init__(self):
        if abs(self.timestep * self.substeps - DT_CONTROL) > 1e-9:
            raise ConfigError(
                f"physics: timestep {self.timestep} x substeps {self.substeps} must equal the control period {DT_CONTROL}")
        if self.integrator not in ("euler", "implicitfast"):
            raise ConfigError(f"physics.integrator {self.integrator!r}: valid are euler, implicitfast")


@dataclass(frozen=True)
class ClosedChain:
    """A parallel linkage: ``motors`` drive ``serial`` joints through equality constraints."""

    name: str
    motors: tuple[str, ...]  # canonical names of the actuated motor joints
    serial: tuple[str, ...]  # canonical names of the serial joints they move
    motor_mjcf: tuple[str, ...]
    serial_mjcf: tuple[str, ...]


def config_dir() -> Path:
    """The project's own config folder (robots/); ``config_dirs`` is the full search order."""
    return paths.ROBOT_CONFIG_DIR


def config_dirs() -> list[tuple[str, Path]]:
    """Config folders in search order (``--robots`` / ``ANY2ANY_ROBOTS``, then robots/)."""
    return paths.robot_config_dirs()


def config_path(name: str) -> Path:
    """The file of robot ``name``: the first ``<name>.toml`` in the config folders."""
    dirs = config_dirs()
    for _, d in dirs:
        p = d / f"{name}.toml"
        if p.is_file():
            return p
    where = "; ".join(f"{o} ({d})" for o, d in dirs)
    raise ConfigError(f"unknown robot {name!r}: no file {name}.toml in {where}; valid robots: {', '.join(names())}")


def names() -> tuple[str, ...]:
    """Robots with a config in the config folders (real ones first, then the rest by name)."""
    found = sorted({p.stem for _, d in config_dirs() for p in d.glob("*.toml")})
    real = [n for n in ("g1", "h1", "oli", "luna", "t1") if n in found]
    return tuple(real + [n for n in found if n not in real])


def real_names() -> tuple[str, ...]:
    return tuple(n for n in names() if not str(read_config(n).get("mjcf", "")).startswith("builtin:"))


def read_config(name: str) -> dict:
    path = config_path(name)
    with open(path, "rb") as f:
        try:
            cfg = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: {one_line(e)}") from None
    cfg["__file__"] = str(path)
    return cfg


def one_line(e) -> str:
    """An exception's message on one line (MuJoCo's parse errors span several)."""
    return " ".join(str(e).split())


_REQUIRED = ("name", "display", "family", "mjcf", "model", "anchor", "feet", "sole", "joints", "bodies")


_KNOWN = set(_REQUIRED) | {
    "model_note", "default_pose", "gains", "gain_override", "action_scale_factor", "closed_chain",
    "paper", "hip_pitch_joints", "__file__", "head_top", "frames", "effort_limit",
}


def _field(cfg, key, kind=None):
    f = cfg["__file__"]
    if key not in cfg:
        raise ConfigError(f"{f}: missing field {key!r}")
    v = cfg[key]
    if kind is not None and not isinstance(v, kind):
        raise ConfigError(f"{f}: field {key!r} must be {kind.__name__}, got {type(v).__name__}")
    return v


def _numbers(v, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))


def validate(cfg: dict) -> None:
    f = cfg["__file__"]
    for k in _REQUIRED:
        _field(cfg, k)
    unknown = set(cfg) - _KNOWN
    if unknown:
        raise ConfigError(f"{f}: unknown field(s) {sorted(unknown)}; valid: {sorted(_KNOWN - {'__file__'})}")
    stem = Path(f).stem
    if cfg["name"] != stem:
        raise ConfigError(f"{f}: name: {cfg['name']!r} differs from the file name; valid: {stem!r} "
                          f"(a robot is looked up by its file name, so the two must agree)")
    if not isinstance(cfg["mjcf"], str) or not cfg["mjcf"]:
        raise ConfigError(f"{f}: mjcf: {cfg['mjcf']!r}; valid: a path to the MJCF (relative to an asset folder, "
                          f"or absolute) or builtin:toy_a / builtin:toy_b")
    feet = cfg["feet"]
    if not (isinstance(feet, list) and len(feet) == 2 and all(isinstance(x, str) for x in feet)):
        raise ConfigError(f"{f}: feet: {feet!r}; valid: [left foot body, right foot body]")
    sole = cfg["sole"]
    if not isinstance(sole, dict) or set(sole) != {"center", "half"}:
        raise ConfigError(f"{f}: sole: {sole!r}; valid: {{ center = [x, y, z], half = [hx, hy] }} "
                          f"in the left foot's body frame, m")
    if not _numbers(sole["center"], 3):
        raise ConfigError(f"{f}: sole.center: {sole['center']!r}; valid: 3 numbers [x, y, z] "
                          f"(the sole's centre in the left foot's body frame, m)")
    if not (_numbers(sole["half"], 2) and all(x > 0 for x in sole["half"])):
        raise ConfigError(f"{f}: sole.half: {sole['half']!r}; valid: 2 positive numbers [hx, hy] "
                          f"(half length along the foot's x, half width along its y, m)")
    for key in ("head_top", "action_scale_factor"):
        v = cfg.get(key, 0.0)
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ConfigError(f"{f}: {key}: {v!r}; valid: a number")
    for pat, v in (cfg.get("default_pose") or {}).items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise ConfigError(f"{f}: default_pose.{pat}: {v!r}; valid: a joint angle in rad")
    if cfg["model"] not in MODELS:
        raise ConfigError(f"{f}: field 'model' = {cfg['model']!r}; valid: {', '.join(MODELS)}")
    for canon, spec in cfg["joints"].items():
        if not (isinstance(spec, list) and len(spec) == 2 and spec[1] in GROUPS):
            raise ConfigError(f"{f}: joints.{canon} must be [mjcf_joint, group] with group in {GROUPS}, got {spec!r}")
    _validate_effort_limit(cfg)
    missing = [k for k in BODY_KEYS if k not in cfg["bodies"]]
    if missing:
        raise ConfigError(f"{f}: bodies is missing canonical key(s) {missing}")
    if cfg["anchor"] not in cfg["bodies"]:
        raise ConfigError(f"{f}: anchor {cfg['anchor']!r} is not a key of bodies")


def _validate_effort_limit(cfg: dict) -> None:
    """``[effort_limit]``: regex on canonical joint names -> the torque (N m) the simulation clamps at."""
    f = cfg["__file__"]
    table = cfg.get("effort_limit", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{f}: effort_limit: {table!r}; valid: a table of regex on canonical joint names -> N m")
    for pat, v in table.items():
        try:
            rx = re.compile(pat)
        except re.error as e:
            raise ConfigError(f"{f}: effort_limit.{pat}: not a regular expression ({e}); valid: a regex on "
                              f"canonical joint names") from None
        if not any(rx.search(c) for c in cfg["joints"]):
            raise ConfigError(f"{f}: effort_limit.{pat}: matches no joint; valid: a regex on the canonical names "
                              f"of [joints] ({', '.join(cfg['joints'])})")
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0 < v < float("inf"):
            raise ConfigError(f"{f}: effort_limit.{pat}: {v!r}; valid: a positive, finite torque in N m")
