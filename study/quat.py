"""Quaternion and rotation math, the one place (wxyz, unit quaternions, broadcast over leading axes).

The functions down to ``projected_gravity`` take numpy or jax arrays and return the same kind
(jax.numpy when any input is a jax array or tracer, else numpy), so the traced environment and
the host-side motion, retarget and metric code share one definition. ``log``, ``continuous``,
``slerp`` and ``heading`` are host-side (numpy, float64): they prepare clips.
"""

from __future__ import annotations

import sys

import numpy as np


def xp_of(*arrays):
    """jax.numpy when any input is a jax array (or tracer), else numpy; jax is never imported here."""
    if "jax" in sys.modules:
        for a in arrays:
            if type(a).__module__.startswith("jax"):
                import jax.numpy as jnp  # already loaded: sys.modules has jax

                return jnp
    return np


def mul(a, b):
    """Hamilton product a * b."""
    xp = xp_of(a, b)
    a, b = xp.asarray(a), xp.asarray(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def conj(q):
    xp = xp_of(q)
    q = xp.asarray(q)
    return q * xp.asarray([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    xp = xp_of(q, v)
    q, v = xp.asarray(q), xp.asarray(v)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def rotate_inv(q, v):
    return rotate(conj(q), v)


def to_matrix(q):
    xp = xp_of(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def yaw(q):
    xp = xp_of(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def from_yaw(psi):
    xp = xp_of(psi)
    h = 0.5 * psi
    z = xp.zeros_like(h)
    return xp.stack([xp.cos(h), z, z, xp.sin(h)], -1)


def angle(q):
    """Rotation angle (rad, in [0, pi]) of unit quaternions; sign-invariant."""
    xp = xp_of(q)
    return 2.0 * xp.arctan2(xp.sqrt(xp.sum(q[..., 1:] ** 2, axis=-1)), xp.abs(q[..., 0]))


def error_angle(a, b):
    """Geodesic angle between orientations a and b (rad): the angle of conj(a) * b."""
    return angle(mul(conj(a), b))


def tan_norm(q):
    """First two columns of the rotation matrix (6,): a continuous orientation feature."""
    xp = xp_of(q)
    m = to_matrix(q)
    return xp.concatenate([m[..., :, 0], m[..., :, 1]], -1)


def projected_gravity(q):
    """World gravity direction (0, 0, -1) in the body frame of q."""
    xp = xp_of(q)
    g = xp.broadcast_to(xp.asarray([0.0, 0.0, -1.0], dtype=q.dtype), q.shape[:-1] + (3,))
    return rotate_inv(q, g)


def gravity_z(q):
    """z component of unit gravity (0, 0, -1) in the frame of q (any norm): ``-cos(tilt)``."""
    xp = xp_of(q)
    q = xp.asarray(q)
    x, y = q[..., 1], q[..., 2]
    n2 = xp.sum(q * q, axis=-1)
    return -(1.0 - 2.0 * (x * x + y * y) / n2)


def gravity_in_frame(q):
    """Unit gravity (0, 0, -1) expressed in the frame of q (any norm): ``R(q)^T g``."""
    xp = xp_of(q)
    q = xp.asarray(q)
    q = q / xp.sqrt(xp.sum(q * q, axis=-1, keepdims=True))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # third row of R(q), negated: R^T (0, 0, -1) = -(R_20, R_21, R_22)
    return -xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)


# ----------------------------------------------------------------------------- host-side (numpy, float64)


def log(q):
    """Rotation vector (axis * angle, rad) of unit quaternions, shortest rotation."""
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(s > 1e-12, ang / np.maximum(s, 1e-300), 2.0)
    return v * k


def continuous(q):
    """Flip signs along axis 0 so consecutive quaternions lie in the same hemisphere."""
    q = np.array(q, np.float64)
    if len(q) < 2:
        return q
    dots = np.sum(q[1:] * q[:-1], -1)
    flips = np.concatenate([np.ones((1,) + dots.shape[1:]), np.cumprod(np.where(dots < 0, -1.0, 1.0), 0)], 0)
    return q * flips[..., None]


def slerp(q0, q1, t):
    """Spherical interpolation between unit quaternions (shortest arc), t in [0, 1] broadcast."""
    t = np.asarray(t, np.float64)[..., None]
    d = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.clip(np.abs(d), 0.0, 1.0)
    theta = np.arccos(d)
    s = np.sin(theta)
    small = s < 1e-8
    s_safe = np.where(small, 1.0, s)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / s_safe)
    w1 = np.where(small, t, np.sin(t * theta) / s_safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def heading(q):
    """The heading (rotation about z) of orientations q (..., 4), from the body x axis on the floor."""
    x = rotate(q, np.broadcast_to([1.0, 0.0, 0.0], q.shape[:-1] + (3,)))
    psi = np.arctan2(x[..., 1], x[..., 0])
    z = np.zeros_like(psi)
    return np.stack([np.cos(psi / 2), z, z, np.sin(psi / 2)], -1)
