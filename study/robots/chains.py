"""The closed chains of a robot (MuJoCo): d(serial joints)/d(motors) of each linkage at its
nominal pose, from the real linkage, so the alignment's ``J_r`` (``study.align``) mixes a
closed-chain target's motors the way its rods do."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

@dataclass(frozen=True, eq=False)
class ChainJacobian:
    """d(serial joints)/d(motors) of one closed chain at its nominal pose."""

    name: str
    motors: tuple[str, ...]  # canonical motor names (policy joints)
    serial: tuple[str, ...]  # canonical serial joint names
    block: np.ndarray  # (len(serial), len(motors))
    motor_angles: np.ndarray  # nominal motor angles (rad)
    serial_angles: np.ndarray  # nominal serial angles (rad)
    residual: float  # max constraint violation at the nominal pose (m)


def _dofs(model: mujoco.MjModel, jid: int) -> list[int]:
    n = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3}.get(int(model.jnt_type[jid]), 1)
    a = int(model.jnt_dofadr[jid])
    return list(range(a, a + n))


def _subtree(model: mujoco.MjModel, roots: Sequence[int]) -> set[int]:
    roots = set(int(r) for r in roots)
    out = set()
    for b in range(model.nbody):
        x = b
        while x > 0:
            if x in roots:
                out.add(b)
                break
            x = int(model.body_parentid[x])
    return out


def _eq_body(model, e: int, which: int) -> int:
    oid = int(model.eq_obj1id[e] if which == 1 else model.eq_obj2id[e])
    if int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE):
        return int(model.site_bodyid[oid])
    return oid


class ChainSetup:
    """The passive coordinates and connect constraints of one chain in a model."""

    def __init__(self, model: mujoco.MjModel, motor_mjcf: Sequence[str], serial_mjcf: Sequence[str], name=""):
        self.model = model
        jid = lambda n: _joint_id(model, n, name)  # noqa: E731
        self.motor_ids = [jid(n) for n in motor_mjcf]
        self.serial_ids = [jid(n) for n in serial_mjcf]
        if len(self.motor_ids) != len(self.serial_ids):
            raise ValueError(f"closed chain {name!r}: {len(self.motor_ids)} motors for {len(self.serial_ids)} "
                             "serial joints; the map must be square")
        sub = _subtree(model, [model.jnt_bodyid[j] for j in self.motor_ids])
        actuated = {int(model.actuator_trnid[i, 0]) for i in range(model.nu)
                    if model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT}
        self.rod_ids = [j for j in range(model.njnt) if int(model.jnt_bodyid[j]) in sub
                        and j not in self.motor_ids and j not in actuated
                        and model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE]
        self.eq_ids = [e for e in range(model.neq) if model.eq_active0[e]
                       and (_eq_body(model, e, 1) in sub or _eq_body(model, e, 2) in sub)]
        if not self.eq_ids:
            raise ValueError(f"closed chain {name!r}: no active equality constraint touches the bodies moved by "
                             f"motors {list(motor_mjcf)}")
        for e in self.eq_ids:
            if model.eq_type[e] != mujoco.mjtEq.mjEQ_CONNECT:
                raise ValueError(f"closed chain {name!r}: equality {model.eq(e).name!r} is not a connect "
                                 "constraint; only connect linkages are supported")
        self.passive = sum((_dofs(model, j) for j in self.serial_ids + self.rod_ids), [])
        self.serial_qadr = [int(model.jnt_qposadr[j]) for j in self.serial_ids]
        self.motor_qadr = [int(model.jnt_qposadr[j]) for j in self.motor_ids]
        self.data = mujoco.MjData(model)

    def residual(self, qpos: np.ndarray, with_jac: bool = True):
        m, d = self.model, self.data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        if with_jac:
            mujoco.mj_comPos(m, d)
        rs, js = [], []
        for e in self.eq_ids:
            pts = []
            for which in (1, 2):
                oid = int(m.eq_obj1id[e] if which == 1 else m.eq_obj2id[e])
                body = _eq_body(m, e, which)
                if int(m.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE):
                    p = d.site_xpos[oid].copy()
                else:
                    anchor = m.eq_data[e, 0:3] if which == 1 else m.eq_data[e, 3:6]
                    p = d.xpos[body] + d.xmat[body].reshape(3, 3) @ anchor
                pts.append((p, body))
            rs.append(pts[0][0] - pts[1][0])
            if with_jac:
                jac = np.zeros((3, m.nv))
                for sign, (p, body) in zip((1.0, -1.0), pts):
                    jp = np.zeros((3, m.nv))
                    mujoco.mj_jac(m, d, jp, None, p, body)
                    jac += sign * jp
                js.append(jac)
        r = np.concatenate(rs)
        return (r, np.concatenate(js)) if with_jac else r

    def solve(self, qpos: np.ndarray, tol: float = 1e-13, max_iter: int = 100) -> tuple[np.ndarray, float]:
        """Move the passive coordinates so the connect constraints hold; the motors stay."""
        q = np.array(qpos, float)
        for _ in range(max_iter):
            r, jac = self.residual(q)
            err = float(np.abs(r).max())
            if err < tol:
                return q, err
            dx = -np.linalg.lstsq(jac[:, self.passive], r, rcond=None)[0]
            dq = np.zeros(self.model.nv)
            dq[self.passive] = dx
            mujoco.mj_integratePos(self.model, q, dq, 1.0)
        err = float(np.abs(self.residual(q, with_jac=False)).max())
        if err > 1e-9:
            raise RuntimeError(f"closed chain: constraints not solved (residual {err:.2e} m after {max_iter} steps)")
        return q, err


def _joint_id(model, name, chain=""):
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if j < 0:
        raise ValueError(f"closed chain {chain!r}: joint {name!r} is not in the model")
    return j


def linkage_jacobian(model: mujoco.MjModel, qpos: np.ndarray, motor_mjcf: Sequence[str],
                     serial_mjcf: Sequence[str], h: float = 1e-4, name: str = ""):
    """Central-difference d serial / d motor of a connect linkage at ``qpos`` (projected first).

    Returns ``(block (n_serial, n_motor), qpos_nominal, residual)``.
    """
    setup = ChainSetup(model, motor_mjcf, serial_mjcf, name)
    q0, res = setup.solve(qpos)
    blk = np.zeros((len(setup.serial_ids), len(setup.motor_ids)))
    for k, adr in enumerate(setup.motor_qadr):
        out = []
        for sgn in (1.0, -1.0):
            q = q0.copy()
            q[adr] += sgn * h
            q, _ = setup.solve(q)
            out.append(q[setup.serial_qadr])
        blk[:, k] = (out[0] - out[1]) / (2 * h)
    return blk, q0, res


@functools.lru_cache(maxsize=32)
def chain_jacobians(robot) -> tuple[ChainJacobian, ...]:
    """Every closed chain of ``robot`` at its standing pose (cached per Robot)."""
    out = []
    for ch in robot.closed_chains:
        blk, q0, res = linkage_jacobian(robot.mj_model, robot.default_qpos, ch.motor_mjcf, ch.serial_mjcf,
                                        name=ch.name)
        m = robot.mj_model
        out.append(ChainJacobian(
            name=ch.name, motors=tuple(ch.motors), serial=tuple(ch.serial), block=blk,
            motor_angles=np.array([q0[m.jnt_qposadr[_joint_id(m, n)]] for n in ch.motor_mjcf]),
            serial_angles=np.array([q0[m.jnt_qposadr[_joint_id(m, n)]] for n in ch.serial_mjcf]),
            residual=res))
    return tuple(out)
