"""Trajectory optimiser: smooth a sampled skeleton q~ (Zhang et al. 2019, Sec. III-D).

    V(q) = sum_t w_t ||q_t - q~_t||^2 + gamma sum_{t=0}^{T-2} ||q_{t+1} - q_t||^2

separates over joints; per joint the normal equations (W + gamma L) q = W q~ are tridiagonal
(L is the path-graph Laplacian: diagonal 1, 2, .., 2, 1 and -1 off the diagonal), so the
optimum is one `jax.lax.linalg.tridiagonal_solve`, exact and O(T).

Data weights w_t: by default every point has a data term (w_t = 1), so gamma = 0 returns q~.
`literal=True` follows the paper's sum over t = 1 .. T-1, which leaves the last point without a
data term (w_{T-1} = 0): the optimum then sets q_{T-1} = q_{T-2}, and gamma = 0 is singular
(an error here).

`q_start` pins q_0 to the robot's current configuration (an equality constraint, eliminated
exactly). Joint limits lo <= q <= hi are enforced by a bound-constrained solve: the
primal-dual active-set method (Hintermueller, Ito & Kunisch 2002), which fixes the points of
the current active set at their bound, solves the tridiagonal system for the rest and updates
the active set from the multipliers. Because W + gamma L is an M-matrix, the iteration is
monotone and reaches the exact constrained optimum in finitely many steps (`max_iter` bounds
them; a final clip guarantees feasibility if it is too small).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hsmm.validate import check_array, check_int, check_positive, is_concrete


def _weights(T: int, literal: bool, dtype) -> jax.Array:
    w = jnp.ones((T,), dtype)
    return w.at[T - 1].set(0.0) if literal else w


def _bands(w: jax.Array, gamma) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Tridiagonal bands (dl, d, du) [T] of A = W + gamma L."""
    T = w.shape[0]
    deg = jnp.full((T,), 2.0, w.dtype).at[0].set(1.0).at[T - 1].set(1.0) if T > 1 else jnp.zeros((1,), w.dtype)
    d = w + gamma * deg
    off = jnp.full((T,), -gamma, w.dtype)
    dl = off.at[0].set(0.0)
    du = off.at[T - 1].set(0.0)
    return dl, d, du


def objective(q: jax.Array, q_tilde: jax.Array, gamma, *, literal: bool = False) -> jax.Array:
    """V(q) for q, q_tilde [T, n]."""
    w = _weights(q.shape[0], literal, q.dtype)
    return jnp.sum(w[:, None] * (q - q_tilde) ** 2) + gamma * jnp.sum((q[1:] - q[:-1]) ** 2)


def _solve_fixed(dl, d, du, rhs, fixed, value):
    """Solve A q = rhs [T, n] with q[fixed] = value[fixed] (fixed [T, n] bool), eliminating the
    fixed entries: their rows become identity rows and their columns move to the right side."""
    fz = fixed.astype(rhs.dtype)
    v = value * fz
    # contributions of fixed neighbours to free rows: A[t, t-1] v[t-1] + A[t, t+1] v[t+1]
    nb = jnp.zeros_like(rhs)
    nb = nb.at[1:].add(dl[1:, None] * v[:-1])
    nb = nb.at[:-1].add(du[:-1, None] * v[1:])
    b = jnp.where(fixed, value, rhs - nb)
    n = rhs.shape[1]
    # per joint bands: [n, T]
    keep_l = 1.0 - fz.T
    dl_j = dl[None, :] * keep_l * jnp.concatenate([jnp.ones((n, 1), rhs.dtype), 1.0 - fz.T[:, :-1]], axis=1)
    du_j = du[None, :] * keep_l * jnp.concatenate([1.0 - fz.T[:, 1:], jnp.ones((n, 1), rhs.dtype)], axis=1)
    d_j = jnp.where(fixed.T, 1.0, d[None, :])
    x = jax.lax.linalg.tridiagonal_solve(dl_j, d_j, du_j, b.T[:, :, None])
    return x[:, :, 0].T


def smooth(
    q_tilde: jax.Array,
    gamma: float,
    *,
    q_start: jax.Array | None = None,
    lower: jax.Array | None = None,
    upper: jax.Array | None = None,
    literal: bool = False,
    max_iter: int = 20,
) -> jax.Array:
    """The minimiser q [T, n] of V for the skeleton q_tilde [T, n] (vmap over trajectories).

    Args:
      q_tilde: [T, n] skeleton (e.g. sampled by `armdn.unroll.generate`).
      gamma: smoothness weight >= 0.
      q_start: [n] optional; pins q_0 to it (the robot's current configuration).
      lower, upper: [n] optional joint limits; the solution satisfies them (see module doc).
      literal: the paper's data term over t = 1 .. T-1 only (the last point has none).
      max_iter: active-set iterations when limits are given.

    Raises:
      ValueError: bad shapes or values, or `literal` with gamma = 0 (singular).
    """
    dims: dict[str, int] = {}
    check_array("q_tilde", q_tilde, ("T", "n"), dims=dims)
    gamma = check_positive("gamma", gamma, allow_zero=True) if is_concrete(gamma) else gamma
    if q_start is not None:
        check_array("q_start", q_start, ("n",), dims=dims)
    for name, lim in (("lower", lower), ("upper", upper)):
        if lim is not None:
            check_array(name, lim, ("n",), dims=dims, finite=False)
    if (lower is not None and upper is not None and is_concrete(lower) and is_concrete(upper)
            and np.any(np.asarray(lower) > np.asarray(upper))):
        raise ValueError(f"lower: expected lower <= upper, got lower {np.asarray(lower)} and upper {np.asarray(upper)}")
    max_iter = check_int("max_iter", max_iter, low=1)
    if literal and ((is_concrete(gamma) and gamma == 0) or (dims["T"] == 1 and q_start is None)):
        raise ValueError("gamma: literal=True leaves the last point without a data term, so gamma = 0 "
                         "(or T = 1) is singular; use gamma > 0 or literal=False")
    q_tilde = jnp.asarray(q_tilde)
    dt = q_tilde.dtype
    lo = jnp.full(q_tilde.shape[1:], -jnp.inf, dt) if lower is None else jnp.asarray(lower, dt)
    hi = jnp.full(q_tilde.shape[1:], jnp.inf, dt) if upper is None else jnp.asarray(upper, dt)
    qs = None if q_start is None else jnp.asarray(q_start, dt)
    return _smooth(q_tilde, jnp.asarray(gamma, dt), qs, lo, hi, literal, max_iter, lower is not None or upper is not None)


def _smooth(q_tilde, gamma, q_start, lo, hi, literal, max_iter, limited):
    T, n = q_tilde.shape
    w = _weights(T, literal, q_tilde.dtype)
    dl, d, du = _bands(w, gamma)
    rhs = w[:, None] * q_tilde
    pin = jnp.zeros((T, n), bool)
    pin_val = jnp.zeros((T, n), q_tilde.dtype)
    if q_start is not None:
        pin = pin.at[0].set(True)
        pin_val = pin_val.at[0].set(q_start)
    q = _solve_fixed(dl, d, du, rhs, pin, pin_val)
    if not limited:
        return q

    def matvec(x):
        y = d[:, None] * x
        y = y.at[1:].add(dl[1:, None] * x[:-1])
        return y.at[:-1].add(du[:-1, None] * x[1:])

    # Primal-dual active set: lam = rhs - A q is the multiplier (upper > 0, lower < 0).
    def body(_, q_lam):
        q, lam = q_lam
        act_hi = (lam + (q - hi) > 0) & ~pin
        act_lo = (lam + (q - lo) < 0) & ~pin & ~act_hi
        fixed = pin | act_hi | act_lo
        val = jnp.where(pin, pin_val, jnp.where(act_hi, hi, lo))
        q = _solve_fixed(dl, d, du, rhs, fixed, val)
        lam = jnp.where(act_hi | act_lo, rhs - matvec(q), 0.0)
        return q, lam

    q, _ = jax.lax.fori_loop(0, max_iter, body, (q, jnp.zeros_like(q)))
    return jnp.where(pin, pin_val, jnp.clip(q, lo, hi))
