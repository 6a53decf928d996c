"""Trajectory retrieval: linear-quadratic tracking (LQT) of a Gaussian sequence by an n-th order integrator.

Each of the d output coordinates (position + gripper) is an n-th order integrator with step dt:
the state x_t = [y_t, y_t', ..., y_t^(n-1)] in [n d], the control u_t = y^(n) in [d], exactly
discretised, x_{t+1} = A x_t + B u_t, y_t = C x_t. Given a reference sequence of Gaussians
N(mu_t, Sigma_t) (the planned HSMM states at the task parameters) the optimum of

    c(u) = sum_{t=0}^{T-1} (C x_t - mu_t)^T Q_t (C x_t - mu_t) + sum_{t=0}^{T-2} u_t^T R u_t,
    Q_t = Sigma_t^-1  (precision-weighted tracking),  R = r I,

from a given x_0 is found by the backward Riccati recursion (a `lax.scan`), then a forward
roll-out (Calinon 2016, Sec. 3, "batch LQR" solved recursively):

    P_{T-1} = C^T Q_{T-1} C,  p_{T-1} = C^T Q_{T-1} mu_{T-1},
    G_t = R + B^T P_{t+1} B,  K_t = G_t^-1 B^T P_{t+1} A,  k_t = G_t^-1 B^T p_{t+1},
    P_t = C^T Q_t C + A^T P_{t+1} (A - B K_t),  p_t = C^T Q_t mu_t + (A - B K_t)^T p_{t+1},
    u_t = -K_t x_t + k_t.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from lfd_common import linalg
from lfd_common.validate import check_array, check_int, check_positive


class Integrator(NamedTuple):
    """Discrete n-th order integrator over d coordinates.

    Fields:
      A: [n d, n d] state transition, A = A1 kron I_d with (A1)_ij = dt^(j-i) / (j-i)! for j >= i.
      B: [n d, d] control matrix, B = B1 kron I_d with (B1)_i = dt^(n-i) / (n-i)!.
      C: [d, n d] output (the 0-th derivative): C = e_1^T kron I_d.
    """

    A: jax.Array
    B: jax.Array
    C: jax.Array


class LQTResult(NamedTuple):
    """Result of `track`.

    Fields:
      x: [T, n d] optimal states x_t (x[0] = x0), ordered [y, y', ..., y^(n-1)].
      y: [T, d] output trajectory C x_t (position + gripper).
      u: [T-1, d] optimal controls (n-th derivative).
      K: [T-1, d, n d] feedback gains: u_t = -K_t x_t + k_t is optimal from any x_t.
      k: [T-1, d] feed-forward terms.
      cost: scalar c(u) at the optimum.
    """

    x: jax.Array
    y: jax.Array
    u: jax.Array
    K: jax.Array
    k: jax.Array
    cost: jax.Array


def integrator(d: int, order: int, dt: float, dtype=jnp.float32) -> Integrator:
    """The exact discretisation of d independent `order`-th order integrators with step dt."""
    n = order
    A1 = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            A1[i, j] = dt ** (j - i) / math.factorial(j - i)
    B1 = np.array([dt ** (n - i) / math.factorial(n - i) for i in range(n)])[:, None]
    C1 = np.eye(1, n)
    eye = np.eye(d)
    return Integrator(jnp.asarray(np.kron(A1, eye), dtype), jnp.asarray(np.kron(B1, eye), dtype),
                      jnp.asarray(np.kron(C1, eye), dtype))


@functools.partial(jax.jit, static_argnames=("order", "dt"))
def track_precision(means: jax.Array, precisions: jax.Array, x0: jax.Array, *, order: int = 2,
                    dt: float = 0.01, r: float | jax.Array = 1e-3) -> LQTResult:
    """LQT with given precision matrices Q_t (may be singular, e.g. 0 for an untracked step).

    Args:
      means: [T, d] references mu_t.  precisions: [T, d, d] Q_t (symmetric PSD).
      x0: [n d] initial state.  order: n.  dt: step.  r: control weight (R = r I).
    """
    T, d = means.shape
    sys = integrator(d, order, dt, means.dtype)
    A, B, C = sys
    R = r * jnp.eye(d, dtype=means.dtype)
    Qx = jnp.einsum("ai,tab,bj->tij", C, precisions, C)  # C^T Q_t C
    qx = jnp.einsum("ai,tab,tb->ti", C, precisions, means)  # C^T Q_t mu_t

    def backward(carry, inp):
        P, p = carry
        Qt, qt = inp
        # [K, k] = Gm^-1 [B^T P A, B^T p] in one solve; Gm = R + B^T P B is symmetric positive definite
        Gm = R + B.T @ P @ B
        Kk = linalg.spd_solve(Gm, jnp.concatenate([B.T @ P @ A, (B.T @ p)[:, None]], axis=1))
        K, k = Kk[:, :-1], Kk[:, -1]
        Acl = A - B @ K
        P_new = Qt + A.T @ P @ Acl
        P_new = 0.5 * (P_new + P_new.T)
        p_new = qt + Acl.T @ p
        return (P_new, p_new), (K, k)

    (_, _), (Ks, ks) = jax.lax.scan(backward, (Qx[-1], qx[-1]), (Qx[:-1], qx[:-1]), reverse=True)

    def forward(x, inp):
        K, k = inp
        u = -K @ x + k
        return A @ x + B @ u, (x, u)

    x_last, (xs, us) = jax.lax.scan(forward, x0, (Ks, ks))
    xs = jnp.concatenate([xs, x_last[None]], 0)
    ys = xs @ C.T
    e = ys - means
    cost = jnp.einsum("ti,tij,tj->", e, precisions, e) + r * jnp.sum(us * us)
    return LQTResult(xs, ys, us, Ks, ks, cost)


def track(means, covs, x0=None, *, order: int = 2, dt: float = 0.01, r: float = 1e-3) -> LQTResult:
    """Smooth trajectory tracking N(mu_t, Sigma_t), t = 0..T-1, with precision weights Q_t = Sigma_t^-1.

    Args:
      means: [T, d] reference means (e.g. the world Gaussians of a planned state sequence).
      covs: [T, d, d] their covariances (symmetric positive-definite).
      x0: [order * d] initial state; default: at means[0] with zero derivatives.
      order: integrator order n (2: double integrator, controls are accelerations).
      dt: time step.
      r: control cost weight.
    Returns:
      LQTResult; `y` [T, d] is the task-space trajectory (position + gripper).
    """
    dims: dict = {}
    check_array("means", means, ("T", "d"), dims=dims)
    check_array("covs", covs, ("T", "d", "d"), dims=dims)
    check_int("order", order, low=1)
    check_positive("dt", dt)
    check_positive("r", r)
    if dims["T"] < 2:
        raise ValueError(f"means: expected at least 2 steps, got T = {dims['T']}")
    means = jnp.asarray(means)
    covs = jnp.asarray(covs, means.dtype)
    n_state = order * dims["d"]
    if x0 is None:
        x0 = jnp.concatenate([means[0], jnp.zeros(n_state - dims["d"], means.dtype)])
    else:
        check_array("x0", x0, (n_state,))
        x0 = jnp.asarray(x0, means.dtype)
    return track_precision(means, linalg.spd_inverse(covs), x0, order=order, dt=float(dt), r=r)
