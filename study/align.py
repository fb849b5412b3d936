"""Kinematic alignment of a target robot to a source policy (paper Sec. 3.3.1).

Level 1 (observation layout): the target's observation terms (``study.schema``, each with a
time axis) are placed into the source policy's layout by ``obs.to_source``, term by term
and step by step, with the joint terms mapped as below.

Level 2 (joint space): a target joint vector ``x`` (N_r) goes to the source layout (T)
through ``Phi_r = J_r D_r^-1 S_r`` and a source-layout vector comes back through
``Phi_r+ = S_r^T D_r J_r^-1``, so ``Phi_r+ Phi_r`` is the identity on matched target
joints (and zero on dropped ones):

- ``S_r`` (T x N_r): ``(S_r)_ij = 1[pi_r(j) = i]`` for the partial injection ``pi_r``
  from canonical joint names. Source joints without a target counterpart are zero
  rows (padded), target joints without a source counterpart are zero columns
  (dropped). A closed-chain target acts in motor space: the motors of a chain are
  matched, in the order the config lists them, onto the source's serial joints of that
  chain (Luna ``left_A/B_achilles`` -> ``left_ankle_pitch/roll``); ``J_r`` then mixes them.
  A chain whose serial joints are not all in the source is dropped as a whole.
- ``D_r`` (T x T): identity except the left/right (hip_pitch, hip_yaw) 2x2 blocks of the
  source layout. Convention (see below): ``D_r^-1`` maps target hip coordinates to
  source hip coordinates, ``D_r`` maps them back.
- ``J_r`` (T x T): identity except, per closed chain, the block of
  d(serial joint)/d(motor) at the nominal pose, from the real linkage (MuJoCo).

Hip convention. Write a robot's hip-pitch axis in the hip's y-z plane as
``u = (0, cos a, -s sin a)`` with ``s = +1`` left, ``-1`` right (the axes read from the
MJCF: Oli left ``(0, 0.906, -0.423)``, Luna left ``(0, 0.866, -0.5)``), so ``a`` is the
signed inclination of each side. To first order a rotation ``theta`` about ``u`` plus a
yaw ``y`` about ``z`` is the rotation vector ``theta u + y z``; on an orthogonal hip (pitch
about ``y``, yaw about ``z``) that is pitch ``cos a * theta`` and yaw ``y - s sin a *
theta``, i.e. ``[p, y]_orth = H(a) [theta, y]`` with the paper's block
``H(a) = [[cos a, 0], [-s sin a, 1]]``. Decomposing the target's rotation vector on the
source's own (pitch axis, yaw axis) gives the target -> source map
``D_r^-1 = H(a_s)^-1 H(a_t) = [[cos a_t / cos a_s, 0], [-s sin(a_t - a_s) / cos a_s, 1]]``
and ``D_r = H(a_t)^-1 H(a_s)``. Hence:

- inclined source, orthogonal target (Oli -> G1, Oli -> H1): ``D_r = H(a_s)``, the paper's
  block form literally ("the source embodiment contains an inclined hip-pitch axis");
- orthogonal source, inclined target (G1 -> Oli, G1 -> Luna): ``D_r^-1 = H(a_t)``, the
  released Any2Any code's observation map (source pitch = cos a * theta, source yaw
  gets -/+ sin a * theta), and ``D_r = H(a_t)^-1`` its action map (pitch / cos a, yaw
  +/- tan a * pitch);
- both inclined (Oli 25 deg -> Luna 30 deg): the exact composition above. It depends
  on the difference ``a_t - a_s`` in the yaw term and on both angles in the pitch gain
  (0.956 here, against cos 5 deg = 0.996 for ``H(a_t - a_s)``, which would wrongly
  tilt the source's yaw axis along with its pitch axis); the two agree to first order
  in both angles;
- both orthogonal: identity.

Closed chains. For each chain of a robot, the nominal pose is the robot's standing
qpos with the chain's passive coordinates (its serial joints and the rod joints in the
subtrees of its motors) solved onto the connect constraints by Gauss-Newton on the
constraint residual (MuJoCo ``mj_jac`` Jacobians, minimum-norm steps, ball joints
integrated with ``mj_integratePos``). Each motor is then moved by +/-h with the other
motors fixed, the constraints solved again, and the serial joint angles read:
central differences give d serial / d motor. A closed-chain *source* is handled too:
its policy slots hold motors, so a serial target value goes through the inverse
block; in general ``J_r = J_source^-1 J_target`` in the source layout.

Joint positions are mapped as offsets from each robot's default pose (``q - q_default``,
what policies observe); velocities, action history and actions are linear and map as
they are. For absolute positions use ``to_source_joint_pos`` / ``to_target_joint_pos``
(``q_src = q0_src + Phi (q - q0_tgt)``; dropped target joints come back at their default).
Actions are joint-position offsets in each robot's own action units (``action_scale`` rad per
unit: G1's ankle 0.44 rad, Oli's 0.11). ``action_units`` chooses how they are mapped:

- ``"normalized"`` (default): the paper's ``a_r = Phi_r+ a~`` on the source policy's output as it
  is, and the observed last action back with ``Phi_r``: ``Phi_action_plus = Phi_plus``,
  ``Phi_action = Phi``. The released Any2Any code does the same: its DoF bridge scatters the
  normalized actions onto the target's joints (unmatched joints get a head default that starts
  at 0), the hip map follows, and the target's own action scale is applied after. A joint the
  alignment only permutes then moves by as many action units on the target as on the source,
  so its offset in radians changes by the ratio of the two robots' scales.
- ``"radians"``: an ablation beyond the paper that keeps the commanded offsets in radians:
  ``a_r = diag(1/scale_r) Phi_r+ diag(scale_s) a~`` and back with
  ``Phi_action = diag(1/scale_s) Phi_r diag(scale_r)``.

``mode="none"`` is the "no alignment" baseline: target vectors are zero-padded or
truncated in the target's own order to length T, ``Phi = eye(T, N_r)``, and actions stay in
the target's action units (``Phi_action = Phi`` whatever ``action_units``): nothing of the
alignment is used.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from study.robots import model as robots
from study.robots.chains import chain_jacobians

MODES = ("aligned", "none")
# How actions are mapped (module docstring): the paper's and the release's map on normalized actions,
# or the same offsets in radians (an ablation beyond the paper).
ACTION_UNITS = ("normalized", "radians")

# Pairs of the paper (source, target); g1 -> t1 is an extra target beyond the paper.
PAIRS = (
    ("g1", "oli"),
    ("g1", "luna"),
    ("g1", "h1"),
    ("oli", "g1"),
    ("oli", "h1"),
    ("oli", "luna"),
    ("g1", "t1"),
)

# ----------------------------------------------------------------------------- matrix builders


def hip_block(alpha: float, side: str) -> np.ndarray:
    """The paper's block ``H(a) = [[cos a, 0], [-/+ sin a, 1]]`` (``-`` left, ``+`` right), ``a`` in rad.

    It maps (pitch about the inclined axis, yaw) of a robot with that hip to the
    (pitch, yaw) of an orthogonal hip, to first order.
    """
    s = _side_sign(side)
    return np.array([[math.cos(alpha), 0.0], [-s * math.sin(alpha), 1.0]])


def _side_sign(side: str) -> int:
    if side not in ("left", "right"):
        raise ValueError(f"side {side!r}; valid: left, right")
    return 1 if side == "left" else -1


def signed_inclination(axis, side: str) -> float:
    """Signed inclination (rad) of a hip-pitch axis in the pelvis frame at the standing pose: ``u = (0, cos a, -/+ sin a)``.

    The x component (none on the robots here) is ignored; mirrored axes give equal
    left and right angles.
    """
    u = np.asarray(axis, float)
    return math.atan2(-_side_sign(side) * u[2], u[1])


def injection(source_names: Sequence[str], target_names: Sequence[str]):
    """Partial injection by equal names: ``pi[j]`` = source index of target joint ``j``, or -1.

    Returns ``(pi, padded, dropped)`` with the padded source names and the dropped target names.
    """
    src_index = {n: i for i, n in enumerate(source_names)}
    if len(src_index) != len(source_names):
        raise ValueError(f"source joint names repeat: {list(source_names)}")
    if len(set(target_names)) != len(target_names):
        raise ValueError(f"target joint names repeat: {list(target_names)}")
    pi = np.array([src_index.get(n, -1) for n in target_names], dtype=np.int64)
    hit = set(int(i) for i in pi if i >= 0)
    padded = tuple(n for i, n in enumerate(source_names) if i not in hit)
    dropped = tuple(n for n, i in zip(target_names, pi) if i < 0)
    return pi, padded, dropped


def scatter_matrix(pi: np.ndarray, t: int) -> np.ndarray:
    """``S`` in {0,1}^{T x N}: ``S[i, j] = 1[pi(j) = i]``."""
    pi = np.asarray(pi)
    s = np.zeros((t, len(pi)))
    for j, i in enumerate(pi):
        if i >= 0:
            s[i, j] = 1.0
    return s


def hip_decoupling(source_names: Sequence[str], alpha_source: Mapping[str, float] | float,
                   alpha_target: Mapping[str, float] | float):
    """``D`` and ``D^-1`` (T x T) on the source layout, angles in rad (a float means both sides).

    ``D^-1 = H(a_s)^-1 H(a_t)`` maps target (hip_pitch, hip_yaw) to source coordinates,
    ``D = H(a_t)^-1 H(a_s)`` maps them back (module docstring). Returns
    ``(D, D_inv, blocks)`` with ``blocks = ((side, (i_pitch, i_yaw), D_block), ...)``
    for the sides whose block is not the identity.
    """
    t = len(source_names)
    d = np.eye(t)
    d_inv = np.eye(t)
    blocks = []
    idx = {n: i for i, n in enumerate(source_names)}
    for side in ("left", "right"):
        a_s = alpha_source[side] if isinstance(alpha_source, Mapping) else float(alpha_source)
        a_t = alpha_target[side] if isinstance(alpha_target, Mapping) else float(alpha_target)
        if math.isclose(a_s, a_t, abs_tol=1e-9):  # same hip (both orthogonal, or equally inclined): identity
            continue
        p, y = f"{side}_hip_pitch", f"{side}_hip_yaw"
        if p not in idx:
            continue
        if y not in idx:
            raise ValueError(f"inclined hip ({math.degrees(a_s):.1f} / {math.degrees(a_t):.1f} deg) but the source "
                             f"has no {y!r} joint to take the yaw component; source joints: {list(source_names)}")
        sg = _side_sign(side)
        c_s, c_t, sin_d = math.cos(a_s), math.cos(a_t), math.sin(a_t - a_s)
        fwd = np.array([[c_t / c_s, 0.0], [-sg * sin_d / c_s, 1.0]])  # D^-1 = H(a_s)^-1 H(a_t): target -> source
        back = np.array([[c_s / c_t, 0.0], [sg * sin_d / c_t, 1.0]])  # D = H(a_t)^-1 H(a_s): source -> target
        ij = np.ix_([idx[p], idx[y]], [idx[p], idx[y]])
        d[ij] = back
        d_inv[ij] = fwd
        blocks.append((side, (idx[p], idx[y]), back))
    return d, d_inv, tuple(blocks)


def chain_matrix(t: int, blocks: Sequence[tuple[Sequence[int], np.ndarray]]) -> np.ndarray:
    """``J`` (T x T): identity with each ``(indices, block)`` written on rows/cols ``indices``."""
    j = np.eye(t)
    for ids, blk in blocks:
        ids = list(ids)
        j[np.ix_(ids, ids)] = blk
    return j


def matrices(source_names: Sequence[str], target_names: Sequence[str], alpha_source=0.0, alpha_target=0.0,
             chain_blocks: Sequence[tuple[Sequence[int], np.ndarray]] = (),
             source_chain_blocks: Sequence[tuple[Sequence[int], np.ndarray]] = ()) -> dict:
    """All Level-2 matrices from canonical (semantic) name lists, hip angles (rad) and chain blocks.

    ``chain_blocks``: target chains, ``(source indices, d serial / d motor)``;
    ``source_chain_blocks``: the source's own chains, same form (they enter inverted).
    Returns a dict with pi, padded, dropped, S, D, D_inv, J, Phi, Phi_plus, hip_blocks.
    """
    t = len(source_names)
    pi, padded, dropped = injection(source_names, target_names)
    s = scatter_matrix(pi, t)
    d, d_inv, hip_blocks = hip_decoupling(source_names, alpha_source, alpha_target)
    j_t = chain_matrix(t, chain_blocks)
    j_s = chain_matrix(t, source_chain_blocks)
    j = np.linalg.solve(j_s, j_t)
    j_inv = np.linalg.solve(j_t, j_s)
    phi = j @ d_inv @ s
    phi_plus = s.T @ d @ j_inv
    return dict(pi=pi, padded=padded, dropped=dropped, S=s, D=d, D_inv=d_inv, J=j, Phi=phi, Phi_plus=phi_plus,
                hip_blocks=hip_blocks)


def semantic_names(robot) -> tuple[str, ...]:
    """Policy joint names with each chain motor replaced by the serial joint it is matched to."""
    sem = {}
    for ch in robot.closed_chains:
        for mot, ser in zip(ch.motors, ch.serial):
            sem[mot] = ser
    return tuple(sem.get(n, n) for n in robot.joint_names)


# ----------------------------------------------------------------------------- Alignment


@dataclass(frozen=True)
class AlignmentArrays:
    """The jit-side form of an Alignment (a pytree: arrays are data, layouts are static)."""

    Phi: jax.Array  # (T, N)
    Phi_plus: jax.Array  # (N, T)
    Phi_action: jax.Array  # (T, N)
    Phi_action_plus: jax.Array  # (N, T)
    q_default_source: jax.Array  # (T,)
    q_default_target: jax.Array  # (N,)


jax.tree_util.register_dataclass(AlignmentArrays,
                                 data_fields=["Phi", "Phi_plus", "Phi_action", "Phi_action_plus",
                                              "q_default_source", "q_default_target"],
                                 meta_fields=[])


@dataclass(frozen=True, eq=False)
class Alignment:
    """Alignment of a target robot to a source policy: the paper's S, D, J, Phi, Phi+ and layouts."""

    source: str
    target: str
    mode: str
    action_units: str  # one of ACTION_UNITS: how Phi_action / Phi_action_plus relate to Phi / Phi+
    source_joints: tuple[str, ...]  # T, source policy order
    target_joints: tuple[str, ...]  # N, target policy order
    pi: np.ndarray  # (N,) source index of each target joint, -1 if dropped
    padded: tuple[str, ...]  # source joints without a target counterpart (zero rows of S)
    dropped: tuple[str, ...]  # target joints without a source counterpart (zero columns of S)
    S: np.ndarray  # (T, N)
    D: np.ndarray  # (T, T); D^-1 maps target hip coordinates to source ones
    J: np.ndarray  # (T, T); motor increments -> serial increments
    Phi: np.ndarray  # (T, N) = J D^-1 S
    Phi_plus: np.ndarray  # (N, T) = S^T D J^-1
    Phi_action: np.ndarray  # (T, N) target -> source actions: Phi, or diag(1/scale_s) Phi diag(scale_t) in radians
    Phi_action_plus: np.ndarray  # (N, T) source -> target actions: Phi+, or diag(1/scale_t) Phi+ diag(scale_s)
    hip_inclination_deg: tuple[float, float]  # (source, target), pelvis frame, standing pose
    hip_blocks: tuple  # ((side, (i_pitch, i_yaw), D block), ...) non-identity blocks of D
    chain_blocks: tuple  # ((chain name, source indices, J block), ...) non-identity blocks of J
    q_default_source: np.ndarray  # (T,)
    q_default_target: np.ndarray  # (N,)

    @property
    def T(self) -> int:
        return len(self.source_joints)

    @property
    def N(self) -> int:
        return len(self.target_joints)

    @property
    def matched(self) -> np.ndarray:
        """(N,) bool: target joints with a source counterpart."""
        return self.pi >= 0

    @property
    def pair(self) -> str:
        return f"{self.source}->{self.target}"

    def round_trip_error(self) -> float:
        """``max |Phi+ Phi - diag(matched)|``: zero when Phi+ inverts Phi on matched joints."""
        return float(np.abs(self.Phi_plus @ self.Phi - np.diag(self.matched.astype(float))).max())

    def jax(self) -> AlignmentArrays:
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return AlignmentArrays(Phi=f(self.Phi), Phi_plus=f(self.Phi_plus), Phi_action=f(self.Phi_action),
                               Phi_action_plus=f(self.Phi_action_plus), q_default_source=f(self.q_default_source),
                               q_default_target=f(self.q_default_target))


def _action_maps(source, target, phi, phi_plus, mode: str, action_units: str):
    """(Phi_action, Phi_action_plus): the joint maps on normalized actions, or in radians between the action units."""
    if mode == "none" or action_units == "normalized":
        return phi.copy(), phi_plus.copy()
    s_s = np.asarray(source.action_scale, float)
    s_t = np.asarray(target.action_scale, float)
    return (phi * s_t[None, :]) / s_s[:, None], (phi_plus * s_s[None, :]) / s_t[:, None]


def make(source, target, mode: str = "aligned", action_units: str = "normalized") -> Alignment:
    """Alignment of ``target`` to a policy of ``source`` (Robot objects or robot names).

    ``action_units``: ``"normalized"`` (the paper's ``a_r = Phi_r+ a~``) or ``"radians"``
    (the same joint offsets in radians); see the module docstring.
    """
    if mode not in MODES:
        raise ValueError(f"alignment mode {mode!r}; valid: {', '.join(MODES)}")
    if action_units not in ACTION_UNITS:
        raise ValueError(f"alignment action_units {action_units!r}; valid: {', '.join(ACTION_UNITS)}")
    if isinstance(source, str) or isinstance(target, str):
        source = robots.load(source) if isinstance(source, str) else source
        target = robots.load(target) if isinstance(target, str) else target
    t, n = source.num_joints, target.num_joints
    common = dict(source=source.name, target=target.name, mode=mode, action_units=action_units,
                  source_joints=tuple(source.joint_names), target_joints=tuple(target.joint_names),
                  hip_inclination_deg=(float(source.hip_inclination_deg), float(target.hip_inclination_deg)),
                  q_default_source=np.array(source.default_joint_pos, float),
                  q_default_target=np.array(target.default_joint_pos, float))
    if mode == "none":
        pi = np.array([j if j < t else -1 for j in range(n)], dtype=np.int64)
        s = np.eye(t, n)
        pa, pap = _action_maps(source, target, s, s.T, mode, action_units)
        return Alignment(pi=pi, padded=tuple(source.joint_names[n:]), dropped=tuple(target.joint_names[t:]),
                         S=s, D=np.eye(t), J=np.eye(t), Phi=s.copy(), Phi_plus=s.T.copy(), Phi_action=pa,
                         Phi_action_plus=pap, hip_blocks=(), chain_blocks=(), **common)

    src_sem, tgt_sem = semantic_names(source), list(semantic_names(target))
    src_idx = {nm: i for i, nm in enumerate(src_sem)}
    # A target chain whose serial joints are not all in the source is dropped whole.
    tgt_blocks, names = [], []
    for cj in chain_jacobians(target):
        if all(s_ in src_idx for s_ in cj.serial):
            tgt_blocks.append(([src_idx[s_] for s_ in cj.serial], cj.block))
            names.append(cj.name)
        else:
            for mot in cj.motors:
                tgt_sem[target.joint_names.index(mot)] = f"{target.name}:{mot}"  # no source counterpart
    src_blocks = [([src_idx[s_] for s_ in cj.serial], cj.block) for cj in chain_jacobians(source)]
    alpha_s = {side: signed_inclination(source.hip_pitch_axis[side], side) for side in ("left", "right")}
    alpha_t = {side: signed_inclination(target.hip_pitch_axis[side], side) for side in ("left", "right")}
    mats = matrices(src_sem, tgt_sem, alpha_s, alpha_t, tgt_blocks, src_blocks)
    chain_report = []
    for cj in chain_jacobians(target):
        if cj.name in names:
            ids = [src_idx[s_] for s_ in cj.serial]
            chain_report.append((f"{target.name}:{cj.name}", tuple(ids), mats["J"][np.ix_(ids, ids)].copy()))
    for cj in chain_jacobians(source):
        ids = [src_idx[s_] for s_ in cj.serial]
        if not any(tuple(ids) == c[1] for c in chain_report):
            chain_report.append((f"{source.name}:{cj.name}", tuple(ids), mats["J"][np.ix_(ids, ids)].copy()))
    pi = mats["pi"]
    hit = {int(x) for x in pi if x >= 0}
    padded = tuple(source.joint_names[i] for i in range(t) if i not in hit)
    dropped = tuple(target.joint_names[j] for j in range(n) if pi[j] < 0)
    pa, pap = _action_maps(source, target, mats["Phi"], mats["Phi_plus"], mode, action_units)
    return Alignment(pi=pi, padded=padded, dropped=dropped, S=mats["S"], D=mats["D"], J=mats["J"], Phi=mats["Phi"],
                     Phi_plus=mats["Phi_plus"], Phi_action=pa, Phi_action_plus=pap, hip_blocks=mats["hip_blocks"],
                     chain_blocks=tuple(chain_report), **common)


# ----------------------------------------------------------------------------- jit-able maps


def _check_last(x, size, what):
    if x.shape[-1] != size:
        raise ValueError(f"{what}: last axis is {x.shape[-1]}, expected {size}")


def _map(matrix, x, what: str):
    """``x (..., n) @ matrix.T`` for one of an alignment's maps (m, n), checked and in float32 or wider."""
    x = jnp.asarray(x)
    m = jnp.asarray(matrix, jnp.result_type(x, jnp.float32))
    _check_last(x, m.shape[1], what)
    return x @ m.T


def to_source_joints(al, x):
    """Target joint vectors (..., N) -> source layout (..., T): ``Phi x`` (offsets, velocities)."""
    return _map(al.Phi, x, "to_source_joints")


def to_target_joints(al, y):
    """Source-layout joint vectors (..., T) -> target (..., N): ``Phi+ y``."""
    return _map(al.Phi_plus, y, "to_target_joints")


def action_to_target(al, a_src):
    """Source policy action (..., T) -> target action (..., N, the target's action units):
    ``Phi_action_plus a~``, i.e. ``Phi+ a~`` ("normalized") or ``diag(1/scale_r) Phi+ diag(scale_s) a~`` ("radians")."""
    return _map(al.Phi_action_plus, a_src, "action_to_target")


def action_to_source(al, a_tgt):
    """Target action (..., N) -> the source policy's layout (..., T): ``Phi_action a``, i.e. ``Phi a``
    ("normalized") or ``diag(1/scale_s) Phi diag(scale_r) a`` ("radians")."""
    return _map(al.Phi_action, a_tgt, "action_to_source")


def to_source_joint_pos(al, q):
    """Absolute target joint positions (..., N) -> absolute source positions: ``q0_s + Phi (q - q0_t)``."""
    q0t = jnp.asarray(al.q_default_target)
    return jnp.asarray(al.q_default_source) + to_source_joints(al, jnp.asarray(q) - q0t)


def to_target_joint_pos(al, q_src):
    """Absolute source-layout positions (..., T) -> absolute target positions: ``q0_t + Phi+ (q - q0_s)``."""
    q0s = jnp.asarray(al.q_default_source)
    return jnp.asarray(al.q_default_target) + to_target_joints(al, jnp.asarray(q_src) - q0s)


# ----------------------------------------------------------------------------- report and CLI


def _fmt_block(b: np.ndarray) -> str:
    return "[" + "; ".join(" ".join(f"{v:+.4f}" for v in row) for row in np.asarray(b)) + "]"


def describe(al: Alignment) -> str:
    """Human-readable report: correspondence, padded/dropped joints, D and J blocks, round trip."""
    units = al.action_units + (" (unused: mode none maps actions by Phi)" if al.mode == "none" else "")
    lines = [f"alignment {al.pair} (mode {al.mode}): T = {al.T} source joints, N = {al.N} target joints",
             f"action units: {units}",
             f"hip inclination (deg, pelvis frame, standing pose): source {al.hip_inclination_deg[0]:.2f}, "
             f"target {al.hip_inclination_deg[1]:.2f}", ""]
    w = max(len(n) for n in al.target_joints)
    lines.append(f"{'#':>3}  {'target joint':<{w}}  ->  source joint (index)")
    for j, nm in enumerate(al.target_joints):
        i = int(al.pi[j])
        lines.append(f"{j:>3}  {nm:<{w}}  ->  " + (f"{al.source_joints[i]} ({i})" if i >= 0 else "(dropped)"))
    lines += ["", f"padded source joints (zero rows): {', '.join(al.padded) or '-'}",
              f"dropped target joints (zero columns): {', '.join(al.dropped) or '-'}", ""]
    if al.hip_blocks:
        lines.append("D_r non-identity blocks (rows/cols: source hip_pitch, hip_yaw; D^-1 maps target -> source):")
        for side, (ip, iy), blk in al.hip_blocks:
            lines.append(f"  {side:<5} ({al.source_joints[ip]}, {al.source_joints[iy]}): D = {_fmt_block(blk)}  "
                         f"D^-1 = {_fmt_block(np.linalg.inv(blk))}")
    else:
        lines.append("D_r: identity")
    if al.chain_blocks:
        lines.append("J_r non-identity blocks (J_r = J_source^-1 J_target; a target chain gives d serial / d motor "
                     "at the nominal pose, a source chain its inverse):")
        for name, ids, blk in al.chain_blocks:
            cols = ", ".join(al.source_joints[i] for i in ids)
            lines.append(f"  {name:<16} ({cols}): J = {_fmt_block(blk)}")
    else:
        lines.append("J_r: identity")
    lines += ["", f"round trip max|Phi+ Phi - I| on matched joints: {al.round_trip_error():.3e}"]
    return "\n".join(lines)


def _cli(args) -> int:
    src = robots.load(args.source, args.assets)
    tgt = robots.load(args.target, args.assets)
    print(describe(make(src, tgt, mode=args.mode, action_units=args.action_units)))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("align", help="joint correspondence and alignment matrices of a (source, target) pair",
                              description="Print the kinematic alignment of TARGET to a SOURCE policy.")
    p.add_argument("source", help="source robot (the pretrained policy's)")
    p.add_argument("target", help="target robot")
    p.add_argument("--mode", default="aligned", choices=MODES, help="'none' = zero-pad/truncate baseline")
    p.add_argument("--action-units", default="normalized", choices=ACTION_UNITS,
                   help="'normalized' = the paper's a_r = Phi+ a~ (default); 'radians' = the same offsets in rad")
    p.add_argument("--assets", help="folder with the upstream robot files (else ANY2ANY_ASSETS, ../shared/robots)")
    p.set_defaults(func=_cli)
