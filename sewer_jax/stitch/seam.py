"""The optimal seam between consecutive unrolled frames (the paper's dynamic programming).

Consecutive frames overlap along the pipe axis: in the overlap rows ``u`` (``h_D`` of them)
both frames see the same wall. The seam chooses, for every column ``v`` around the
circumference, the row ``s_v`` where frame ``n`` hands over to frame ``n + 1`` (rows
``u < s_v`` come from frame ``n``, rows ``u ≥ s_v`` from ``n + 1``). Its cost is the paper's

    w_{v+1}(u) = α D(u, v+1) + min_{u'} ( β (u − u')² / h_D + w_v(u') ),
    D = |G_n − G_{n+1}| / 255  (grey values),

so the seam runs where the frames agree and does not fray. Pixels that either frame did not
see cost :data:`UNSEEN_COST` each, so the seam stays inside the common view.

**Wrap-around.** The columns form a circle: column ``cols − 1`` neighbours column 0, so a
seam is closed and its jump from the last column back to the first is charged like any other.
The exact closed optimum is found by fixing the seam's row at column 0 to each candidate
``r`` in turn (vmapped): the DP then starts from ``w_0 = α D(·, 0)`` at row ``r`` only, and
the closing cost ``β (s_{cols−1} − r)² / h_D`` is added at the end; the best ``r`` wins.
That is ``h_D`` DPs of ``cols · h_D²`` operations each — a few hundred thousand per candidate
for the overlaps used here. The forward pass and the backtracking are ``lax.scan`` over
columns.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from sewer_jax.stitch.lighting import grey

# The cost of a seam pixel where either frame saw nothing (a difference of 4 × full scale).
UNSEEN_COST = 4.0
_FORBIDDEN_COST = 1e4  # a row outside the seam's margin: never worth it, and finite


def seam_difference(previous: jax.Array, current: jax.Array, previous_valid: jax.Array,
                    current_valid: jax.Array) -> jax.Array:
    """The paper's ``D = |G_n − G_{n+1}| / 255`` over the overlap, :data:`UNSEEN_COST` where
    either frame is unseen. Images ``[h_D, cols(, C)]``."""
    difference = jnp.abs(grey(previous.astype(jnp.float32)) - grey(current.astype(jnp.float32)))
    return jnp.where(previous_valid & current_valid, difference / 255.0, UNSEEN_COST)


def _jump_cost(height: int, beta: float) -> jax.Array:
    rows = jnp.arange(height, dtype=jnp.float32)
    return beta * (rows[:, None] - rows[None, :]) ** 2 / height  # [to u, from u']


def _forward(cost: jax.Array, jump: jax.Array, start: jax.Array):
    """DP from column 0 (initial costs ``start[h]``) → (final costs ``[h]``, the costs of
    every column ``[cols − 1, h]`` before the last, for the backtracking).

    Only minima are taken here; the argmin is recomputed along the one winning path in
    :func:`_backtrack` (an argmin per state and column is what makes the DP slow on CPU).
    """

    def step(w, column_cost):
        return column_cost + jnp.min(jump + w[None, :], axis=1), w

    return jax.lax.scan(step, start, cost[:, 1:].T)


def _backtrack(last_row: jax.Array, history: jax.Array, jump: jax.Array) -> jax.Array:
    """The rows of the path ending at ``last_row``: at each column, the predecessor that
    achieved the minimum (``history[v]`` = the costs at column ``v``)."""

    def step(row, w):
        previous = jnp.argmin(jump[row] + w)
        return previous, row

    first, rows = jax.lax.scan(step, last_row, history, reverse=True)
    return jnp.concatenate([first[None], rows])


def seam_cost(cost: jax.Array, seam: jax.Array, beta: float, *, wrap: bool = True) -> jax.Array:
    """The total cost of ``seam[cols]`` through ``cost[h, cols]`` (``cost`` already ``α D``),
    with the jump from the last column back to the first if ``wrap``."""
    height = cost.shape[0]
    along = jnp.take_along_axis(cost, seam[None, :], axis=0).sum()
    neighbours = jnp.roll(seam, -1) if wrap else seam[1:]
    jumps = (neighbours - seam[: neighbours.shape[0]]).astype(jnp.float32) ** 2
    return along + beta * jumps.sum() / height


@functools.partial(jax.jit, static_argnames=("wrap", "margin"))
def optimal_seam(difference: jax.Array, alpha: float = 1.0, beta: float = 0.5, *,
                 wrap: bool = True, margin: int = 0) -> jax.Array:
    """The minimum-cost seam through ``difference[h_D, cols]`` → ``rows[cols]`` (int32).

    ``rows[v]`` is the first row of column ``v`` taken from the later frame. With ``wrap``
    (the pipe), the seam is closed around the circumference; without, its ends are free
    (an ordinary image). With ``margin``, the seam keeps to rows ``margin … h_D − margin``
    (the room a blend around it needs inside the overlap).
    """
    height = difference.shape[0]
    cost = alpha * difference.astype(jnp.float32)
    if margin > 0:
        rows = jnp.arange(height)[:, None]
        cost = jnp.where((rows >= margin) & (rows <= height - margin), cost, _FORBIDDEN_COST)
    jump = _jump_cost(height, beta)
    if not wrap:
        final, history = _forward(cost, jump, cost[:, 0])
        return _backtrack(jnp.argmin(final), history, jump).astype(jnp.int32)

    candidates = jnp.arange(height)

    def closed_from(first_row):
        start = jnp.where(candidates == first_row, cost[:, 0], jnp.inf)
        final, history = _forward(cost, jump, start)
        closing = final + jump[first_row]  # jump[r, u] = β (r − u)² / h: last column → first
        last_row = jnp.argmin(closing)
        return closing[last_row], last_row, history

    totals, last_rows, histories = jax.vmap(closed_from)(candidates)
    best = jnp.argmin(totals)
    return _backtrack(last_rows[best], histories[best], jump).astype(jnp.int32)


def straight_seam(height: int, cols: int) -> jax.Array:
    """The straight cut in the middle of the overlap (the plain mosaic's hand-over row)."""
    return jnp.full((cols,), height // 2, jnp.int32)
