"""Quaternion and rotation helpers (wxyz, jnp; broadcast over leading axes)."""

from __future__ import annotations

import jax.numpy as jnp


def mul(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def rotate_inv(q, v):
    return rotate(conj(q), v)


def to_matrix(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def yaw(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def from_yaw(psi):
    h = 0.5 * psi
    z = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), z, z, jnp.sin(h)], -1)


def angle(q):
    """Rotation angle (rad, in [0, pi]) of unit quaternions."""
    return 2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), jnp.abs(q[..., 0]))


def error_angle(a, b):
    """Geodesic angle between orientations a and b (rad)."""
    return angle(mul(conj(a), b))


def tan_norm(q):
    """First two columns of the rotation matrix (6,): a continuous orientation feature."""
    m = to_matrix(q)
    return jnp.concatenate([m[..., :, 0], m[..., :, 1]], -1)


def projected_gravity(q):
    """World gravity direction (0, 0, -1) in the body frame of q."""
    g = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], dtype=q.dtype), q.shape[:-1] + (3,))
    return rotate_inv(q, g)
