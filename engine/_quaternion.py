"""Scalar quaternion and vector helpers for the numba kernels.

Quaternions are unit quaternions ``(w, x, y, z)`` passed as four floats, vectors as three floats, so
that kernels never allocate. A sphere's orientation ``q`` maps body-frame vectors to the lab frame:
``v_lab = q v_body q*``.
"""
import math

from numba import njit, types
from numba.extending import intrinsic


@njit(cache=True, inline="always")
def qmul(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product a*b."""
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@njit(cache=True, inline="always")
def qconj_mul(aw, ax, ay, az, bw, bx, by, bz):
    """conj(a)*b: the rotation of b seen from the frame a."""
    return qmul(aw, -ax, -ay, -az, bw, bx, by, bz)


@njit(cache=True, inline="always")
def qmatrix(w, x, y, z):
    """Rotation matrix (row-major 9-tuple) of the unit quaternion q: ``R v = q v q*``."""
    x2 = 2.0 * x
    y2 = 2.0 * y
    z2 = 2.0 * z
    xx = x * x2
    yy = y * y2
    zz = z * z2
    xy = x * y2
    xz = x * z2
    yz = y * z2
    wx = w * x2
    wy = w * y2
    wz = w * z2
    return (1.0 - yy - zz, xy - wz, xz + wy,
            xy + wz, 1.0 - xx - zz, yz - wx,
            xz - wy, yz + wx, 1.0 - xx - yy)


@njit(cache=True, inline="always")
def mat_vec(r, vx, vy, vz):
    """R v for a row-major 9-tuple R."""
    return (r[0] * vx + r[1] * vy + r[2] * vz,
            r[3] * vx + r[4] * vy + r[5] * vz,
            r[6] * vx + r[7] * vy + r[8] * vz)


@njit(cache=True, inline="always")
def mat_t_vec(r, vx, vy, vz):
    """R^T v for a row-major 9-tuple R."""
    return (r[0] * vx + r[3] * vy + r[6] * vz,
            r[1] * vx + r[4] * vy + r[7] * vz,
            r[2] * vx + r[5] * vy + r[8] * vz)


@njit(cache=True, inline="always")
def qlog(w, x, y, z):
    """Rotation vector (axis * angle, angle in [0, pi]) of the unit quaternion (w, x, y, z).

    Below 0.1 rad (|(x, y, z)| = sin(a/2) < 0.05: every bond at rest or under load) by the series of
    (2 asin(s) / s), which needs no division and no square root; the first term left out is 1e-20
    relative. Larger rotations by 2 atan2(s, w) / s.
    """
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s2 = x * x + y * y + z * z
    if s2 < 2.5e-3:
        f = 2.0 + s2 * (1.0 / 3.0 + s2 * (3.0 / 20.0 + s2 * (5.0 / 56.0 + s2 * (35.0 / 576.0 + s2 * (
            63.0 / 1408.0 + s2 * (231.0 / 6656.0))))))
    else:
        s = math.sqrt(s2)
        f = 2.0 * math.atan2(s, w) / s
    return f * x, f * y, f * z


@njit(cache=True, inline="always")
def qexp_rotvec(rx, ry, rz):
    """Unit quaternion of the rotation vector r (angle |r| about r/|r|).

    Small angles (every DEM step) use the Taylor series of cos(a/2) and sin(a/2)/a, exact to rounding for
    |r| < 1e-2; larger angles use the trigonometric form.
    """
    a2 = rx * rx + ry * ry + rz * rz
    if a2 < 1e-4:
        c = 1.0 - a2 / 8.0 + a2 * a2 / 384.0
        s = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        a = math.sqrt(a2)
        c = math.cos(0.5 * a)
        s = math.sin(0.5 * a) / a
    return c, s * rx, s * ry, s * rz


@njit(cache=True, inline="always")
def cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@intrinsic
def fma(typingctx, a, b, c):
    """a b + c rounded once (LLVM's fma: the same bits on every machine, in hardware or in libm)."""
    def codegen(context, builder, signature, args):
        return builder.fma(*args)
    return types.float64(types.float64, types.float64, types.float64), codegen


@njit(cache=True, inline="always")
def dot3(ax, ay, az, bx, by, bz):
    """a . b in the fused order of numpy's dot of two 3-vectors on x86-64 with FMA (OpenBLAS ddot):
    the same bits as the numpy code it replaced where that ran, and on every machine."""
    return fma(az, bz, fma(ay, by, ax * bx))


@njit(cache=True)
def vector_norm(v):
    """|v| of a 1-D float array, summed in one fused chain ``fma(v_k, v_k, ...)`` from v_0 v_0.

    Generated networks and bond rest states use this, not ``np.linalg.norm``: numpy's 1-D norm is
    BLAS ddot, whose kernel (and with it the last bit) depends on the machine, and a last bit in a rest
    length or a first direction changes a whole run. For 3- and 4-vectors this is the order OpenBLAS
    sums in on x86-64 with FMA (checked bitwise on 600,000 random vectors each: the networks built
    before are bitwise those built now); ``tests/test_network.py`` checks it against exact rational
    arithmetic, so it holds on any hardware.
    """
    if v.shape[0] == 0:
        return 0.0
    s = v[0] * v[0]
    for k in range(1, v.shape[0]):
        s = fma(v[k], v[k], s)
    return math.sqrt(s)
