"""Small dense linear algebra written as plain XLA arithmetic: Cholesky, triangular and general solves.

hsmm's Gaussians and LQT factor matrices of a handful of rows (d = 2 to 11), batched over
episodes, states and frames, many of them independent of each other in one program. `jnp.linalg`
hands each batched factorisation to a LAPACK custom call; on a CPU, jaxlib 0.10 splits such a
call's batch over the intra-op thread pool and waits for the parts. When as many of these calls
run at once as the pool has threads (two on a 2-core machine), every thread waits for parts that
no free thread is left to run, and the program hangs for good (gdb on the hsmm planner at 250
episodes: both pool threads in `lapack_strsm_ffi` -> `ParallelBatchMap` -> `BlockingCounter::Wait`;
the planner of 64 and 128 episodes ran). Here a matrix of at most `MAX_UNROLLED` rows is factored
by the textbook recursions unrolled over its entries, so those programs hold no custom call.
Larger matrices go to `jnp.linalg` / `jax.scipy.linalg`. The IK of `envs.sawyer` keeps
`jnp.linalg.solve`: it solves one system per iteration of a sequential scan, never two at once,
and unrolled there it doubled the planner's compile time.

Conventions follow `jnp.linalg`: a is [..., n, n]; b is [..., n] (a vector) or [..., n, m];
leading dimensions broadcast. Gradients are those of the arithmetic (no custom rules).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MAX_UNROLLED = 12  # the largest n factored by the unrolled recursions (n^3 / 6 scalar steps)


def _as_matrix(a: jax.Array, b: jax.Array) -> tuple[jax.Array, bool]:
    """(b as [..., n, m], whether b was a vector [..., n])."""
    vector = b.ndim == a.ndim - 1
    return (b[..., None] if vector else b), vector


def cholesky(a: jax.Array) -> jax.Array:
    """Lower L with L L^T = (a + a^T) / 2 (the symmetrised input, as `jnp.linalg.cholesky`).

    Cholesky-Banachiewicz, entry by entry: L_jj = sqrt(a_jj - sum_{k<j} L_jk^2),
    L_ij = (a_ij - sum_{k<j} L_ik L_jk) / L_jj for i > j. Where a is not positive definite a
    pivot is NaN, and so is every entry computed from it.
    """
    n = a.shape[-1]
    if n > MAX_UNROLLED:
        return jnp.linalg.cholesky(a)
    a = 0.5 * (a + jnp.swapaxes(a, -1, -2))
    zero = jnp.zeros_like(a[..., 0, 0])
    L = [[zero] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(a[..., j, j] - sum((L[j][k] * L[j][k] for k in range(j)), zero))
        for i in range(j + 1, n):
            L[i][j] = (a[..., i, j] - sum((L[i][k] * L[j][k] for k in range(j)), zero)) / L[j][j]
    return jnp.stack([jnp.stack(row, axis=-1) for row in L], axis=-2)


def solve_triangular(l: jax.Array, b: jax.Array, *, lower: bool = True, trans: bool = False) -> jax.Array:
    """x with op(l) x = b, op(l) = l or l^T (`trans`), l triangular [..., n, n] (lower or upper).

    Substitution row by row: with op(l) lower, x_i = (b_i - sum_{k<i} op(l)_ik x_k) / op(l)_ii
    (forward); upper, the same from the last row up (back).
    """
    n = l.shape[-1]
    bm, vector = _as_matrix(l, b)
    if n > MAX_UNROLLED:
        out = jax.scipy.linalg.solve_triangular(l, bm, lower=lower, trans=1 if trans else 0)
        return out[..., 0] if vector else out
    op = (lambda i, k: l[..., k, i]) if trans else (lambda i, k: l[..., i, k])
    forward = lower != trans  # op(l) is lower triangular
    x = [None] * n
    for i in (range(n) if forward else range(n - 1, -1, -1)):
        acc = bm[..., i, :]
        for k in (range(i) if forward else range(i + 1, n)):
            acc = acc - op(i, k)[..., None] * x[k]
        x[i] = acc / op(i, i)[..., None]
    out = jnp.stack(x, axis=-2)
    return out[..., 0] if vector else out


def cho_solve(l: jax.Array, b: jax.Array) -> jax.Array:
    """x with L L^T x = b for the lower Cholesky factor l: L y = b, then L^T x = y."""
    return solve_triangular(l, solve_triangular(l, b, lower=True), lower=True, trans=True)


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for a symmetric positive-definite a (through its Cholesky factor)."""
    return cho_solve(cholesky(a), b)


def spd_inverse(a: jax.Array) -> jax.Array:
    """a^-1 of a symmetric positive-definite a, symmetrised."""
    eye = jnp.broadcast_to(jnp.eye(a.shape[-1], dtype=a.dtype), a.shape)
    inv = spd_solve(a, eye)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))


def solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """x with a x = b for an invertible a: Gaussian elimination with partial pivoting.

    At column j the row of largest |a_ij| (i >= j) is swapped into row j of [a | b], and the rows
    below are eliminated; back substitution on the upper triangle then gives x. The swaps are
    selects (no gathers), so the batch stays one fused computation.
    """
    n = a.shape[-1]
    bm, vector = _as_matrix(a, b)
    if n > MAX_UNROLLED:
        out = jnp.linalg.solve(a, bm)
        return out[..., 0] if vector else out
    batch = jnp.broadcast_shapes(a.shape[:-2], bm.shape[:-2])
    a = jnp.broadcast_to(a, batch + a.shape[-2:])
    bm = jnp.broadcast_to(bm, batch + bm.shape[-2:])
    rows = [jnp.concatenate([a[..., i, :], bm[..., i, :]], axis=-1) for i in range(n)]  # [..., n + m]
    for j in range(n):
        mags = jnp.stack([jnp.abs(rows[i][..., j]) for i in range(j, n)], axis=-1)
        pick = jnp.argmax(mags, axis=-1) + j  # the pivot row
        pivot = sum((jnp.where((pick == i)[..., None], rows[i], 0.0) for i in range(j, n)), jnp.zeros_like(rows[j]))
        for i in range(j + 1, n):  # the pivot row moves up; row j moves to where the pivot was
            rows[i] = jnp.where((pick == i)[..., None], rows[j], rows[i])
        rows[j] = pivot
        for i in range(j + 1, n):
            rows[i] = rows[i] - (rows[i][..., j] / pivot[..., j])[..., None] * pivot
    upper = jnp.stack([r[..., :n] for r in rows], axis=-2)
    rhs = jnp.stack([r[..., n:] for r in rows], axis=-2)
    x = solve_triangular(upper, rhs, lower=False)
    return x[..., 0] if vector else x
