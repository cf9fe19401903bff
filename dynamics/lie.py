"""Lie-group helpers for SO(3) and SE(3), in the lecture's conventions.

Twists are $\\xi = (v, \\omega)$ and wrenches $F = (f, m)$, linear part first, so that
$F \\cdot \\xi$ is power. The adjoint of $g = (R, d)$ is

$$[\\mathrm{Ad}_g] = \\begin{bmatrix} R & [d]_\\times R \\\\ 0 & R \\end{bmatrix},$$

twists change frame as $\\xi_a = \\mathrm{Ad}_{g_{ab}} \\xi_b$ and wrenches as
$F_a = \\mathrm{Ad}_{g_{ba}}^T F_b$. MJX, brax and Modern Robotics order twists angular-first;
`swap_twist_order` is the one place where lagrax converts.

Every function takes one element (no batch axes); batch with `jax.vmap`. Exponentials are
NaN-safe at zero angle, gradients included (the double-`where` trick of jaxlie and MJX).
"""

import jax.numpy as jnp

__all__ = [
    "hat",
    "vee",
    "exp",
    "inverse",
    "make_pose",
    "adjoint",
    "adjoint_inverse",
    "transform_twist",
    "transform_wrench",
    "swap_twist_order",
]

_SMALL = 1e-8  # below this squared angle the Taylor series are exact to round-off


def _hat3(w):
    zero = jnp.zeros_like(w[0])
    return jnp.array([[zero, -w[2], w[1]], [w[2], zero, -w[0]], [-w[1], w[0], zero]], dtype=w.dtype)


def hat(x):
    """Matrix form of a vector: so(3) for shape (3,), se(3) for a twist of shape (6,).

    $[\\omega]_\\times u = \\omega \\times u$; for $\\xi = (v, \\omega)$,
    $[\\xi] = \\begin{bmatrix} [\\omega]_\\times & v \\\\ 0 & 0 \\end{bmatrix}$.

    Args:
        x: a vector of shape (3,) or a twist (v, w) of shape (6,).

    Returns:
        (3, 3) skew-symmetric matrix, or (4, 4) se(3) matrix.

    Example:
        >>> print(hat(jnp.array([1.0, 2.0, 3.0])))
        [[ 0. -3.  2.]
         [ 3.  0. -1.]
         [-2.  1.  0.]]
    """
    x = jnp.asarray(x)
    if x.shape == (3,):
        return _hat3(x)
    if x.shape == (6,):
        top = jnp.concatenate([_hat3(x[3:]), x[:3, None]], axis=1)
        return jnp.concatenate([top, jnp.zeros((1, 4), x.dtype)], axis=0)
    raise ValueError(f"hat expects a vector of shape (3,) or a twist of shape (6,), got {x.shape}")


def vee(X):
    """Inverse of `hat`: (3, 3) skew matrix -> (3,), (4, 4) se(3) matrix -> twist (6,)."""
    X = jnp.asarray(X)
    if X.shape == (3, 3):
        return jnp.stack([X[2, 1], X[0, 2], X[1, 0]])
    if X.shape == (4, 4):
        return jnp.concatenate([X[:3, 3], vee(X[:3, :3])])
    raise ValueError(f"vee expects a (3, 3) or (4, 4) matrix, got {X.shape}")


def _rodrigues_coefficients(theta2):
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3 as functions of t^2, finite with finite
    gradients at t = 0: the unsafe branch is fed a dummy angle where it is not selected."""
    small = theta2 < _SMALL
    safe2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    t = jnp.sqrt(safe2)
    s, c = jnp.sin(t), jnp.cos(t)
    A = jnp.where(small, 1.0 - theta2 / 6.0, s / t)
    B = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - c) / safe2)
    C = jnp.where(small, 1.0 / 6.0 - theta2 / 120.0, (t - s) / (safe2 * t))
    return A, B, C


def exp(x):
    """Exponential map: rotation vector (3,) -> SO(3), or twist (6,) -> SE(3).

    For $\\xi\\theta = (v, \\omega)$ with $\\theta = |\\omega|$:
    $R = I + \\frac{\\sin\\theta}{\\theta}[\\omega] + \\frac{1-\\cos\\theta}{\\theta^2}[\\omega]^2$,
    $p = (I + \\frac{1-\\cos\\theta}{\\theta^2}[\\omega]
    + \\frac{\\theta-\\sin\\theta}{\\theta^3}[\\omega]^2) v$. A pure translation
    ($\\omega = 0$) gives $R = I$, $p = v$.

    Args:
        x: rotation vector (3,) or twist times angle (6,), e.g. a screw axis times q.

    Returns:
        (3, 3) rotation or (4, 4) homogeneous transform.

    Example:
        >>> S = jnp.array([0.0, -1.0, 0.0, 0.0, 0.0, 1.0])  # about z through (1, 0, 0)
        >>> T = exp(S * jnp.pi / 2)
        >>> print(T[:3, 3].round(4) + 0.0)  # the origin swung a quarter turn about the axis
        [ 1. -1.  0.]
    """
    x = jnp.asarray(x)
    if x.shape not in ((3,), (6,)):
        raise ValueError(f"exp expects a rotation vector (3,) or a twist (6,), got {x.shape}")
    w = x[-3:]
    W = _hat3(w)
    W2 = W @ W
    A, B, C = _rodrigues_coefficients(jnp.dot(w, w))
    eye = jnp.eye(3, dtype=x.dtype)
    R = eye + A * W + B * W2
    if x.shape == (3,):
        return R
    p = (eye + B * W + C * W2) @ x[:3]
    return make_pose(R, p)


def make_pose(R, p):
    """Homogeneous transform (4, 4) from a rotation (3, 3) and a translation (3,)."""
    R, p = jnp.asarray(R), jnp.asarray(p)
    dtype = jnp.result_type(R, p)
    top = jnp.concatenate([R.astype(dtype), p.astype(dtype)[:, None]], axis=1)
    bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=dtype)
    return jnp.concatenate([top, bottom], axis=0)


def inverse(T):
    """Inverse of a rigid transform: $(R, d)^{-1} = (R^T, -R^T d)$, shape (4, 4)."""
    R, d = T[:3, :3], T[:3, 3]
    return make_pose(R.T, -R.T @ d)


def adjoint(T):
    """Adjoint $[\\mathrm{Ad}_g] = [[R, [d]_\\times R], [0, R]]$ of $g = (R, d)$, shape (6, 6).

    Example:
        >>> T = make_pose(jnp.eye(3), jnp.array([1.0, 0.0, 0.0]))
        >>> print(adjoint(T) @ jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))  # spin about z at x=1
        [ 0. -1.  0.  0.  0.  1.]
    """
    R, d = T[:3, :3], T[:3, 3]
    zero = jnp.zeros_like(R)
    return jnp.block([[R, _hat3(d) @ R], [zero, R]])


def adjoint_inverse(T):
    """$[\\mathrm{Ad}_g]^{-1} = [\\mathrm{Ad}_{g^{-1}}] = [[R^T, -R^T [d]_\\times], [0, R^T]]$."""
    R, d = T[:3, :3], T[:3, 3]
    zero = jnp.zeros_like(R)
    return jnp.block([[R.T, -R.T @ _hat3(d)], [zero, R.T]])


def transform_twist(T_ab, xi_b):
    """Twist in frame b expressed in frame a: $\\xi_a = \\mathrm{Ad}_{g_{ab}} \\xi_b$, (6,)."""
    R, d = T_ab[:3, :3], T_ab[:3, 3]
    w = R @ xi_b[3:]
    return jnp.concatenate([R @ xi_b[:3] + jnp.cross(d, w), w])


def transform_wrench(T_ba, F_b):
    """Wrench in frame b expressed in frame a: $F_a = \\mathrm{Ad}_{g_{ba}}^T F_b$, (6,).

    With $g_{ba} = (R, d)$ the block transpose is $[[R^T, 0], [-R^T [d]_\\times, R^T]]$
    (as $[d]^T = -[d]$), so $f_a = R^T f_b$ and $m_a = R^T (m_b - d \\times f_b)$.
    """
    R, d = T_ba[:3, :3], T_ba[:3, 3]
    f, m = F_b[:3], F_b[3:]
    return jnp.concatenate([R.T @ f, R.T @ (m - jnp.cross(d, f))])


def swap_twist_order(x):
    """Swap the halves of a 6-vector (or the first axis of a (6, k) array).

    Converts between lagrax's (v, w) / (f, m) order and the angular-first order of MJX, brax
    and Modern Robotics. It is its own inverse.
    """
    x = jnp.asarray(x)
    if x.shape[0] != 6:
        raise ValueError(f"swap_twist_order expects a leading axis of length 6, got {x.shape}")
    return jnp.concatenate([x[3:], x[:3]], axis=0)
