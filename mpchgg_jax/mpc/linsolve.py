"""Small symmetric positive-definite solves for the Newton systems of the MPC solver.

The solver's Newton systems are tiny (n = 16 planar, 24 in 3-D) and batched. The library route —
``lax.linalg.cholesky`` then two triangular solves — is one solver-library call each: cheap on the
CPU (LAPACK), but on the GPU the batched Cholesky call alone costs ~0.2 ms whatever the batch up to
4,096, and the solve makes 16 of them (measured on an H100).

``spd_solve(..., method="pallas")`` does the whole solve in one Pallas kernel instead: the matrices
are laid out entry-major (``(n·n, m)``, one column per system), each lane of a block of 128 systems
runs a Cholesky in column loops, then both substitutions. ``method="unrolled"`` is the same
Cholesky written out for the fixed n as plain elementwise array code, left to XLA to fuse. No
pivoting is needed (SPD); a matrix that is not positive definite gives NaN, as the library route
does.

Differentiable (reverse mode: ``x = A⁻¹b`` gives ``b̄ = A⁻¹x̄``, ``Ā = −b̄ xᵀ``, through the same
kernel) and batched by ``vmap`` without Pallas' per-element grid: a vmapped call is one call on the
stacked systems. ``interpret=True`` runs the kernel on any backend (the CPU tests use it).
"""

from __future__ import annotations

import functools
import os
from typing import Literal

import jax
import jax.numpy as jnp

Method = Literal["auto", "library", "pallas", "unrolled"]
_BLOCK = 128  # systems per Pallas program (one per lane of four warps)
ENV_VAR = "MPCHGG_JAX_LINEAR_SOLVER"
METHODS = ("auto", "library", "pallas", "unrolled")


def resolve_method(method: Method) -> Literal["library", "pallas", "unrolled"]:
    """'auto' → 'library' for now, on every backend. On an H200 the kernel gave LAPACK's solutions
    (3.6e-7 relative, n = 16), but compiling it took more than a minute: the n = 24 check and a
    whole solve did not finish in 50–60 s. So the
    kernel is opt-in ('pallas', now in column loops, not yet timed on a GPU) until its compile time
    and speed are measured, as is 'unrolled' (the Cholesky written out as plain elementwise array
    code, for XLA to fuse). The environment variable ``MPCHGG_JAX_LINEAR_SOLVER`` ('library',
    'pallas' or 'unrolled'), where set, decides what 'auto' means."""
    if method not in METHODS:
        raise ValueError(f"linear solver must be one of {METHODS}, got {method!r}")
    if method == "auto":
        forced = os.environ.get(ENV_VAR, "")
        if forced:
            if forced not in METHODS[1:]:
                raise ValueError(f"{ENV_VAR} must be one of {METHODS[1:]}, got {forced!r}")
            return forced
        return "library"
    return method


def spd_solve(a: jax.Array, b: jax.Array, method: Method = "auto", interpret: bool | None = None) -> jax.Array:
    """Solve ``a x = b`` for a stack of SPD matrices ``a (…, n, n)`` and right-hand sides ``b (…, n)``.

    Only the lower triangle of ``a`` is read. Returns ``x (…, n)``; NaN where ``a`` is not positive
    definite. ``interpret`` (Pallas route only) defaults to True off the GPU, where Pallas has no
    compiler for this kernel: correct but slow, for tests.
    """
    if a.ndim < 2 or a.shape[-1] != a.shape[-2] or b.shape != a.shape[:-1]:
        raise ValueError(f"need a (..., n, n) and b (..., n) with the same leading shape, got {a.shape} and {b.shape}")
    resolved = resolve_method(method)
    if resolved == "library":
        c = jax.lax.linalg.cholesky(a, symmetrize_input=False)
        y = jax.lax.linalg.triangular_solve(c, b[..., None], left_side=True, lower=True)
        return jax.lax.linalg.triangular_solve(c, y, left_side=True, lower=True, transpose_a=True)[..., 0]
    if resolved == "unrolled":
        return _solver("unrolled")(a, b)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    return _solver("interpret" if interpret else "pallas")(a, b)


def _written_out(get_a, get_b, n: int) -> list:
    """Cholesky ``L Lᵀ = A`` written out for the fixed n, then ``L y = b`` and ``Lᵀ x = y``; every
    entry is an array over the systems (``get_a(i, j)``, ``get_b(i)``). Returns x's n entries."""
    L = {}
    inv = [None] * n
    for j in range(n):
        s = get_a(j, j)
        for k in range(j):
            s = s - L[j, k] * L[j, k]
        d = jnp.sqrt(s)
        inv[j] = 1.0 / d
        for i in range(j + 1, n):
            t = get_a(i, j)
            for k in range(j):
                t = t - L[i, k] * L[j, k]
            L[i, j] = t * inv[j]
    y = []
    for i in range(n):
        s = get_b(i)
        for k in range(i):
            s = s - L[i, k] * y[k]
        y.append(s * inv[i])
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k, i] * x[k]
        x[i] = s * inv[i]
    return x


def _unrolled(a: jax.Array, b: jax.Array) -> jax.Array:
    """The written-out solve as elementwise array code over the leading axes (no kernel)."""
    n = b.shape[-1]
    return jnp.stack(_written_out(lambda i, j: a[..., i, j], lambda i: b[..., i], n), axis=-1)


# --- the Pallas route -------------------------------------------------------------------------

def _kernel(a_ref, b_ref, x_ref, l_ref, *, n: int):
    """Each lane: Cholesky of its n×n matrix (entries of A in rows i·n + j), then L y = b, Lᵀ x = y.

    Column loops (``fori_loop``) rather than code written out for n: the kernel's size does not
    grow with n³ (the written-out form took over a minute to compile on an H200). L is kept in
    ``l_ref`` (an extra output used as scratch; its diagonal holds 1/L_jj), y and then x in
    ``x_ref``; each lane only ever reads back what it wrote itself.
    """
    from jax.experimental import pallas as pl

    def row(ref, r):
        return ref[pl.ds(r, 1), :]

    def put(ref, r, v):
        ref[pl.ds(r, 1), :] = v

    def column(j, carry):
        s = jax.lax.fori_loop(0, j, lambda k, s: s - row(l_ref, j * n + k) ** 2, row(a_ref, j * n + j))
        inv = 1.0 / jnp.sqrt(s)
        put(l_ref, j * n + j, inv)

        def below(i, carry):
            t = jax.lax.fori_loop(0, j, lambda k, t: t - row(l_ref, i * n + k) * row(l_ref, j * n + k),
                                  row(a_ref, i * n + j))
            put(l_ref, i * n + j, t * inv)
            return carry

        return jax.lax.fori_loop(j + 1, n, below, carry)

    jax.lax.fori_loop(0, n, column, 0)

    def forward(i, carry):  # y_i = (b_i − Σ_{k<i} L_ik y_k) / L_ii, into x_ref
        s = jax.lax.fori_loop(0, i, lambda k, s: s - row(l_ref, i * n + k) * row(x_ref, k), row(b_ref, i))
        put(x_ref, i, s * row(l_ref, i * n + i))
        return carry

    jax.lax.fori_loop(0, n, forward, 0)

    def backward(r, carry):  # x_i = (y_i − Σ_{k>i} L_ki x_k) / L_ii, i = n−1 … 0, in place
        i = n - 1 - r
        s = jax.lax.fori_loop(i + 1, n, lambda k, s: s - row(l_ref, k * n + i) * row(x_ref, k), row(x_ref, i))
        put(x_ref, i, s * row(l_ref, i * n + i))
        return carry

    jax.lax.fori_loop(0, n, backward, 0)


def _pallas_call(a2: jax.Array, b2: jax.Array, interpret: bool) -> jax.Array:
    """a2 (m, n, n), b2 (m, n) → x (m, n) through the kernel."""
    from jax.experimental import pallas as pl

    m, n = b2.shape
    mp = -(-m // _BLOCK) * _BLOCK
    pow2 = lambda k: 1 << (k - 1).bit_length()
    rows, rows_b = pow2(n * n), pow2(n)
    eye = jnp.eye(n, dtype=a2.dtype).reshape(n * n, 1)
    at = a2.reshape(m, n * n).T  # (n·n, m): one column per system
    at = jnp.concatenate([at, jnp.broadcast_to(eye, (n * n, mp - m))], axis=1)  # padding: identities
    at = jnp.pad(at, ((0, rows - n * n), (0, 0)))
    bt = jnp.pad(b2.T, ((0, rows_b - n), (0, mp - m)))
    spec = lambda r: pl.BlockSpec((r, _BLOCK), lambda i: (0, i))
    xt, _ = pl.pallas_call(
        functools.partial(_kernel, n=n),
        out_shape=(jax.ShapeDtypeStruct((rows_b, mp), a2.dtype), jax.ShapeDtypeStruct((rows, mp), a2.dtype)),
        grid=(mp // _BLOCK,),
        in_specs=[spec(rows), spec(rows_b)],
        out_specs=(spec(rows_b), spec(rows)),
        interpret=interpret,
        name="spd_solve",
    )(at, bt)
    return xt[:n, :m].T


@functools.cache
def _solver(kind: Literal["pallas", "interpret", "unrolled"]):
    """Our differentiable, vmappable Cholesky solve: the Pallas kernel (compiled or interpreted)
    or the written-out array code, with the closed-form gradient either way."""

    if kind == "unrolled":
        batched = _unrolled  # array code: vmap's own rule batches it
    else:
        @jax.custom_batching.custom_vmap
        def batched(a, b):
            shape = b.shape
            a2, b2 = a.reshape((-1,) + a.shape[-2:]), b.reshape(-1, shape[-1])
            return _pallas_call(a2, b2, kind == "interpret").reshape(shape)

        @batched.def_vmap
        def batched_vmap(axis_size, in_batched, a, b):
            # vmap stacks the systems and makes one call, instead of Pallas' grid axis per element.
            a_b, b_b = in_batched
            a = a if a_b else jnp.broadcast_to(a, (axis_size,) + a.shape)
            b = b if b_b else jnp.broadcast_to(b, (axis_size,) + b.shape)
            return batched(a, b), True

    @jax.custom_vjp
    def solve(a, b):
        return batched(a, b)

    def fwd(a, b):
        x = batched(a, b)
        return x, (a, x)

    def bwd(res, x_bar):
        a, x = res
        b_bar = solve(a, x_bar)  # a stands for the symmetric matrix of its lower triangle
        # x depends on the lower triangle only: the gradient of the symmetric completion, folded
        # there (its symmetric part, all a symmetric perturbation sees, is the library route's).
        m = -b_bar[..., :, None] * x[..., None, :]
        m2 = m + jnp.swapaxes(m, -1, -2)
        return jnp.tril(m2) - 0.5 * jnp.eye(a.shape[-1], dtype=a.dtype) * m2, b_bar

    solve.defvjp(fwd, bwd)
    return solve
