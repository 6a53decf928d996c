"""Trajectory optimiser: smooth a sampled skeleton q~ (Zhang et al. 2019, Sec. III-D).

    V(q) = sum_t w_t ||q_t - q~_t||^2 + gamma sum_{t=0}^{T-2} ||q_{t+1} - q_t||^2

separates over joints. Per joint V = q'Aq - 2 b'q + const with A = W + gamma L and b = W q~
(L is the path-graph Laplacian: diagonal 1, 2, .., 2, 1 and -1 off the diagonal), so A is
tridiagonal and the unconstrained optimum is one `jax.lax.linalg.tridiagonal_solve` of
A q = b, exact and O(T).

Data weights w_t: by default every point has a data term (w_t = 1), so gamma = 0 returns q~.
`literal=True` follows the paper's sum over t = 1 .. T-1, which leaves the last point without a
data term (w_{T-1} = 0): the optimum then sets q_{T-1} = q_{T-2}, and gamma = 0 is singular
(an error here).

`q_start` pins q_0 to the robot's current configuration (an equality constraint: q_0 is
eliminated and its column moves to the right-hand side).

Joint limits lo <= q <= hi make each joint a strictly convex box-constrained QP,
min f(q) = 1/2 q'Aq - b'q over lo <= q <= hi (f = V/2 + const), solved exactly by the
projected Newton method of Bertsekas (1982, "Projected Newton methods for optimization problems
with simple constraints", SIAM J. Control Optim. 20). With g = Aq - b, D = diag(A) and P the
projection onto the box (q_0 = q_start, if pinned, is a box of width 0), one step is

    r   = q - P(q - D^-1 g)                          scaled projected gradient, 0 iff KKT
    eps = min(||r||_inf, s)                          s: the problem's scale, below
    I   = {t: q_t <= lo_t + eps, g_t > 0} u {t: q_t >= hi_t - eps, g_t < 0} u {pinned}
    p_F = -(A_FF)^-1 g_F,  p_I = -g_I / A_II         one tridiagonal solve on the free set F
    q  <- q(a) = P(q + a p) for the first a in 1, 1/2, .., 2^-40 with
          f(q) - f(q(a)) >= sigma (a g_F'A_FF^-1 g_F + g_I'(q_I - q_I(a))),  sigma = 1e-4.

Why it converges: every iterate is feasible and f decreases strictly at every step, so no
active set can recur (the primal-dual active-set iteration, which has no such descent, cycles
on two-sided limits). For f strictly convex with a Lipschitz gradient the Armijo step exists
and every limit point of the iterates is stationary (Bertsekas 1982), i.e. the unique
minimiser; near it (under strict complementarity) the eps-active set I is the optimal active
set and the full step a = 1 solves the reduced system exactly, so the iteration ends in
finitely many steps. Their number is a handful on typical data; it grows when long stretches
at a limit must be released, as a bound point is freed only once its free neighbour's gradient
turns (up to about 600 for T = 2000, gamma = 1e6 and limits at the 45% / 55% quantiles of a
random walk).

Convergence test and flag: the `lax.while_loop` (per joint, vmapped over joints) starts at
the projection of the unconstrained optimum and stops when

    ||r||_inf <= tol * s,   s = max(|q~|, |lo|, |hi|, |q_start|) over the joint's finite entries,

the KKT conditions of the box QP to a relative `tol` (default 64 machine epsilons; r is in the
units of q). It also stops after `max_iter` tridiagonal solves (the unconstrained one
counts) or when no step size passes the Armijo test (rounding noise). Nothing clips the
result: q is always the last, feasible iterate, and `return_info=True` adds a `SmoothInfo`
whose `converged` [n] says whether the test held, i.e. whether q is the constrained optimum.
Without limits the solve is direct and differentiable, and `converged` checks the same
residual (it fails only for singular or non-finite systems); with limits the while loop
supports forward-mode but not reverse-mode differentiation.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lfd_common.validate import check_array, check_int, check_positive, is_concrete

_SIGMA = 1e-4  # Armijo sufficient-decrease constant
_LINE_SEARCH = 40  # step sizes tried per iteration: 1, 1/2, .., 2^-40


class SmoothInfo(NamedTuple):
    """Convergence report of `smooth(..., return_info=True)`, one entry per joint ([n]).

    residual: ||q - P(q - D^-1 (Aq - b))||_inf / s, the scaled KKT residual (module doc).
    iterations: tridiagonal solves used (1 without limits).
    converged: residual <= tol; False means q is feasible but not the constrained optimum.
    """

    residual: jax.Array
    iterations: jax.Array
    converged: jax.Array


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


# Per-joint kernels on [T] vectors; `_smooth` vmaps them over joints.

def _matvec(bands, x):
    """A x for the bands (dl, d, du) of A and x [..., T]."""
    dl, d, du = bands
    y = d * x
    y = y.at[..., 1:].add(dl[1:] * x[..., :-1])
    return y.at[..., :-1].add(du[:-1] * x[..., 1:])


def _solve_free(bands, fixed, rhs):
    """y [T] with A_FF y_F = rhs_F on the free set F = ~fixed and y = 0 on `fixed`: the fixed
    rows become identity rows and their columns drop out."""
    dl, d, du = bands
    keep = (~fixed).astype(rhs.dtype)
    one = jnp.ones((1,), rhs.dtype)
    dl_f = dl * keep * jnp.concatenate([one, keep[:-1]])
    du_f = du * keep * jnp.concatenate([keep[1:], one])
    d_f = jnp.where(fixed, 1.0, d)
    y = jax.lax.linalg.tridiagonal_solve(dl_f, d_f, du_f, jnp.where(fixed, 0.0, rhs)[:, None])
    return y[:, 0]


def _residual(bands, b, lo, hi, q):
    """Gradient g = Aq - b and the scaled projected gradient r = q - P(q - g / diag A)."""
    g = _matvec(bands, q) - b
    return g, q - jnp.clip(q - g / bands[1], lo, hi)


def _unconstrained(bands, b, pin, pin_val):
    """The minimiser of 1/2 q'Aq - b'q with q[pin] = pin_val[pin]."""
    v = jnp.where(pin, pin_val, 0.0)
    return v + _solve_free(bands, pin, b - _matvec(bands, v))


def _projected_newton(bands, b, lo, hi, pin, q0, tol_abs, scale, max_iter):
    """Projected Newton (module doc) for one joint from the feasible q0 [T]; returns
    (q, residual, iterations) with iterations counting the solve that produced q0."""
    dtype = b.dtype

    def cond(state):
        k, _, res, stalled = state
        return (k < max_iter) & (res > tol_abs) & ~stalled

    def body(state):
        k, q, res, _ = state
        g, _ = _residual(bands, b, lo, hi, q)
        eps = jnp.minimum(res, scale)
        at_bound = ((q <= lo + eps) & (g > 0)) | ((q >= hi - eps) & (g < 0))
        fixed = at_bound | pin
        p = jnp.where(fixed, jnp.where(pin, 0.0, -g / bands[1]), _solve_free(bands, fixed, -g))
        newton = -jnp.sum(jnp.where(fixed, 0.0, g * p))  # g_F' A_FF^-1 g_F >= 0

        def trial(m):
            a = jnp.asarray(0.5, dtype) ** m
            q_a = jnp.clip(q + a * p, lo, hi)
            s = q_a - q
            # f(q) - f(q_a), from the step itself (no cancellation of two large f values)
            decrease = -(s @ g + 0.5 * s @ _matvec(bands, s))
            predicted = a * newton - jnp.sum(jnp.where(at_bound, g * s, 0.0))
            return q_a, (decrease >= _SIGMA * predicted) & (decrease > 0)

        def ls_cond(ls):
            m, _, ok = ls
            return ~ok & (m < _LINE_SEARCH)

        def ls_body(ls):
            m, _, _ = ls
            return (m + 1, *trial(m + 1))

        _, q_a, ok = jax.lax.while_loop(ls_cond, ls_body, (jnp.asarray(0, jnp.int32), *trial(0)))
        q = jnp.where(ok, q_a, q)
        _, r = _residual(bands, b, lo, hi, q)
        return k + 1, q, jnp.max(jnp.abs(r)), ~ok

    _, r0 = _residual(bands, b, lo, hi, q0)
    state = (jnp.asarray(1, jnp.int32), q0, jnp.max(jnp.abs(r0)), jnp.asarray(False))
    k, q, res, _ = jax.lax.while_loop(cond, body, state)
    return q, res, k


@partial(jax.jit, static_argnames=("literal", "max_iter", "limited"))
def _smooth(q_tilde, gamma, q_start, lo, hi, tol, *, literal, max_iter, limited):
    T, n = q_tilde.shape
    dt = q_tilde.dtype
    w = _weights(T, literal, dt)
    bands = _bands(w, gamma)
    b = (w[:, None] * q_tilde).T  # [n, T]
    pin = jnp.zeros((T,), bool)
    pin_val = jnp.zeros((n, T), dt)
    lo_t = jnp.broadcast_to(lo[:, None], (n, T))
    hi_t = jnp.broadcast_to(hi[:, None], (n, T))
    parts = [jnp.abs(q_tilde)] + [jnp.where(jnp.isfinite(x), jnp.abs(x), 0.0)[None] for x in (lo, hi)]
    if q_start is not None:
        pin = pin.at[0].set(True)
        pin_val = pin_val.at[:, 0].set(q_start)
        lo_t = lo_t.at[:, 0].set(q_start)
        hi_t = hi_t.at[:, 0].set(q_start)
        parts.append(jnp.abs(q_start)[None])
    scale = jnp.maximum(jnp.max(jnp.concatenate(parts), axis=0), jnp.finfo(dt).tiny)  # [n]
    q0 = jax.vmap(_unconstrained, in_axes=(None, 0, None, 0))(bands, b, pin, pin_val)
    if limited:
        q0 = jnp.clip(q0, lo_t, hi_t)
        q, res, k = jax.vmap(_projected_newton, in_axes=(None, 0, 0, 0, None, 0, 0, 0, None))(
            bands, b, lo_t, hi_t, pin, q0, tol * scale, scale, max_iter)
    else:
        # free rows only: the pinned entry holds q_start exactly
        _, r = jax.vmap(_residual, in_axes=(None, 0, 0, 0, 0))(bands, b, lo_t, hi_t, q0)
        q, res, k = q0, jnp.max(jnp.abs(jnp.where(pin, 0.0, r)), axis=1), jnp.ones((n,), jnp.int32)
    res = res / scale
    return q.T, SmoothInfo(res, k, res <= tol)


def smooth(
    q_tilde: jax.Array,
    gamma: float,
    *,
    q_start: jax.Array | None = None,
    lower: jax.Array | None = None,
    upper: jax.Array | None = None,
    literal: bool = False,
    max_iter: int | None = None,
    tol: float | None = None,
    return_info: bool = False,
) -> jax.Array | tuple[jax.Array, SmoothInfo]:
    """The minimiser q [T, n] of V for the skeleton q_tilde [T, n] (vmap over trajectories).

    Args:
      q_tilde: [T, n] skeleton (e.g. sampled by `armdn.unroll.generate`).
      gamma: smoothness weight >= 0.
      q_start: [n] optional; pins q_0 to it (the robot's current configuration); it must lie
        within the limits.
      lower, upper: [n] optional joint limits (-inf / inf: no limit); the solution satisfies
        them, and is the constrained optimum when `converged` (see module doc).
      literal: the paper's data term over t = 1 .. T-1 only (the last point has none).
      max_iter: bound on the tridiagonal solves per joint when limits are given (projected
        Newton steps + 1); default max(100, T).
      tol: the KKT tolerance, relative to the problem's scale (module doc); default
        64 * machine epsilon of q_tilde's dtype.
      return_info: also return a `SmoothInfo` (residual, iterations, converged; [n] each).

    Returns:
      q [T, n], or (q, info) with `return_info=True`.

    Raises:
      ValueError: bad shapes or values (non-finite q_tilde or q_start, NaN limits, lower >
        upper, q_start outside the limits, gamma < 0), or `literal` with gamma = 0 (singular).
    """
    dims: dict[str, int] = {}
    check_array("q_tilde", q_tilde, ("T", "n"), dims=dims)
    gamma = check_positive("gamma", gamma, allow_zero=True) if is_concrete(gamma) else gamma
    if q_start is not None:
        check_array("q_start", q_start, ("n",), dims=dims)
    for name, lim, bad in (("lower", lower, np.inf), ("upper", upper, -np.inf)):
        if lim is not None:
            check_array(name, lim, ("n",), dims=dims, finite=False)
            if is_concrete(lim):
                v = np.asarray(lim)
                if np.any(np.isnan(v) | (v == bad)):
                    i = int(np.argmax(np.isnan(v) | (v == bad)))
                    raise ValueError(f"{name}: expected numbers or {-bad} (no limit), got {v[i]} at index {i}")
    if (lower is not None and upper is not None and is_concrete(lower) and is_concrete(upper)
            and np.any(np.asarray(lower) > np.asarray(upper))):
        raise ValueError(f"lower: expected lower <= upper, got lower {np.asarray(lower)} and upper {np.asarray(upper)}")
    if q_start is not None and is_concrete(q_start):
        qs = np.asarray(q_start)
        for name, lim, outside in (("lower", lower, np.less), ("upper", upper, np.greater)):
            if lim is not None and is_concrete(lim) and np.any(outside(qs, np.asarray(lim))):
                raise ValueError(f"q_start: expected q_start within [lower, upper], got q_start {qs} "
                                 f"and {name} {np.asarray(lim)}")
    max_iter = max(100, dims["T"]) if max_iter is None else check_int("max_iter", max_iter, low=1)
    if literal and ((is_concrete(gamma) and gamma == 0) or (dims["T"] == 1 and q_start is None)):
        raise ValueError("gamma: literal=True leaves the last point without a data term, so gamma = 0 "
                         "(or T = 1) is singular; use gamma > 0 or literal=False")
    q_tilde = jnp.asarray(q_tilde)
    dt = q_tilde.dtype
    tol = 64 * float(jnp.finfo(dt).eps) if tol is None else check_positive("tol", tol)
    lo = jnp.full(q_tilde.shape[1:], -jnp.inf, dt) if lower is None else jnp.asarray(lower, dt)
    hi = jnp.full(q_tilde.shape[1:], jnp.inf, dt) if upper is None else jnp.asarray(upper, dt)
    qs = None if q_start is None else jnp.asarray(q_start, dt)
    q, info = _smooth(q_tilde, jnp.asarray(gamma, dt), qs, lo, hi, jnp.asarray(tol, dt), literal=literal,
                      max_iter=max_iter, limited=lower is not None or upper is not None)
    return (q, info) if return_info else q
