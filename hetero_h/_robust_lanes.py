"""The lane scheduler of batched robust searches (private; used by `hetero_h.robust`).

Under `vmap` on CPU, [`robust_homography`][hetero_h.robust_homography] runs its hypothesis
loops on a few lanes fed from a queue of the pairs ([`_lanes`][]), so that a pair whose search
has stopped stops costing, and its local optimisation and final fit as `lax.map` over chunks
of pairs ([`_chunked_map`][]). Both are generic in the per-pair step; why the search is
batched so is written down in `docs/design.md` ("Batched").
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

#: search lanes when `robust_homography` is batched on CPU (see `robust._batched`)
LANES = 8
#: pairs per chunk of the local optimisation and final fit when batched on CPU: `FINISH_CHUNK`
#: without the `Fit`, `LANES` with it (its O(n²) residual matrices)
FINISH_CHUNK = 64


class _LaneCarry(NamedTuple):
    """The scheduler's loop state: `lane` (L,) the pair on each lane (≥ P: none left),
    `next_pair` the first pair not yet started, `states` the search states on the lanes and
    `out` the final states of all pairs (those still searching: their initial states)."""

    lane: Any
    next_pair: Any
    states: Any
    out: Any


def _lanes(P, bat, search_step, init_all):
    """The searches of `P` pairs on `LANES` lanes (a work queue): each iteration draws one batch
    on every lane; a lane whose pair has finished writes that pair's state out and takes the
    next pair. A finished pair stops costing (in a chunk of a `vmap`, every pair waits for the
    slowest: at 50 % outliers the hypotheses drawn have median 112 and max 240), and the lanes
    keep each batch's scores in cache. Returns the final states of all pairs (as `init_all`)."""
    L = LANES
    take = lambda tree, idx: jax.tree.map(lambda a: a[idx], tree)  # noqa: E731

    def body(c: _LaneCarry) -> _LaneCarry:
        ls, go = jax.vmap(search_step)(take(bat, jnp.minimum(c.lane, P - 1)), c.states)
        done = (c.lane < P) & ~go
        w = jnp.where(done, c.lane, P)  # out of range: dropped
        out = jax.tree.map(lambda o, v: o.at[w].set(v, mode="drop"), c.out, ls)
        lane = jnp.where(done, c.next_pair + jnp.cumsum(done) - 1, c.lane).astype(jnp.int32)
        next_pair = (c.next_pair + jnp.sum(done)).astype(jnp.int32)
        fresh = take(init_all, jnp.minimum(lane, P - 1))
        ls = jax.tree.map(lambda f, v: jnp.where(done.reshape((L,) + (1,) * (v.ndim - 1)), f, v), fresh, ls)
        return _LaneCarry(lane, next_pair, ls, out)

    lane = jnp.arange(L, dtype=jnp.int32)
    carry = _LaneCarry(lane, jnp.int32(L), take(init_all, lane), init_all)
    return jax.lax.while_loop(lambda c: jnp.any(c.lane < P), body, carry).out


def _chunked_map(fn, args, size, chunk):
    """`vmap(fn)(*args)` as `lax.map` over chunks of `chunk` (the last padded with copies)."""
    k = -(-size // chunk)
    pad = k * chunk - size

    def chunks(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((k, chunk) + a.shape[1:])

    out = jax.lax.map(lambda c: jax.vmap(fn)(*c), jax.tree.map(chunks, args))
    return jax.tree.map(lambda a: a.reshape((k * chunk,) + a.shape[2:])[:size], out)
