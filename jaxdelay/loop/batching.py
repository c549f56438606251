"""Running code written for one draw on a whole batch, laid out batch-last, in blocks of ``BLOCK`` draws.

The kernel's step is written for one draw, and the same code runs a whole batch laid out *batch-last*: every
leaf gains a trailing draw axis (``x`` of shape ``(B,)``, ``P`` of ``(n, n, B)``; see
``jaxdelay.model.regulator``). This is not ``jax.vmap``: under vmap the draw axis of the scan carry comes
first, so the innermost, contiguous axis of every array is an equation index of length ``n = p_max + 3``
(8 at p = 5) and XLA's loops run over a handful of elements; batch-last, the innermost axis holds the draws
and every operation of the step is one long vector operation (``benchmarks/throughput.py`` measures it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["BLOCK", "LONG_BLOCK", "LONG_N", "batched", "block_size", "gather"]

#: Draws per block: a batch runs as consecutive blocks of this many draws (the last one padded). Callers pad
#: batches to whole multiples of it, which are whole multiples of ``LONG_BLOCK`` too.
BLOCK = 64
#: Draws per block from ``n = p_max + 3 >= LONG_N`` on (``block_size``).
LONG_BLOCK = 32
LONG_N = 33


def block_size(n: int) -> int:
    """Draws per block for vectors of length ``n``: ``BLOCK``, or ``LONG_BLOCK`` from ``n >= LONG_N`` on.

    A block's P and P^-1, ``2 n^2`` doubles per draw, fit this machine's 1 MB L2 cache per core in blocks of 64
    up to ``n = 32``; past it blocks of 32 are faster (measured, 2 devices, same run: 1.49x at p = 50, 1.55x
    at p = 100; at p = 5 to 20 blocks of 64 are as fast or faster, ``benchmarks/README.md``). Smaller blocks
    are slower (16 lanes: 0.54x at p = 50) or round differently (8 lanes: XLA:CPU then computes some draws
    with other instructions). 32 lanes give every draw the bits it has in blocks of 64 (the default study,
    and p = 50 and 100 of the throughput study, compared column by column)."""
    return BLOCK if n < LONG_N else LONG_BLOCK


def gather(history, index):
    """``history[index]`` with a per-draw index (a gather along the first axis, batch axes trailing)."""
    return jnp.take_along_axis(history, index[None], axis=0)[0]


def batched(fn, block: int | None = None):
    """Run ``fn``, written for one draw, on batch-first pytrees, in blocks of ``block`` (default ``BLOCK``) draws
    laid out batch-last.

    ``fn``'s outputs must each carry the draw axis last (any leaf computed from the draws does). The
    batch is padded to a whole number of blocks (copies of its last draw, dropped afterwards), and the
    blocks run one after another (``jax.lax.map``), each with its draw axis moved last.

    Why blocks: with the whole scan compiled into one function (``jaxdelay._xla``), a step's cost is
    its passes over the ``(n, n, B)`` matrices P and P^-1; 64 draws keep them in this machine's L2 cache
    at every p up to 20 (``python benchmarks/xla_settings.py``, per device, draw-steps/s at p = 5 / 20:
    1.43e7 / 1.77e6 in blocks of 32, 1.35e7 / 2.27e6 of 64, 1.23e7 / 1.73e6 of 128, 9.9e6 / 1.31e6 of
    256; below 32 draws XLA's loops stop vectorizing well). Why always whole blocks: a draw past the last
    whole vector is computed by scalar code that contracts multiplies and adds into FMAs differently, and
    one ulp of difference becomes 1e-9 within 100 steps of this closed loop. Every draw running in a
    block of exactly ``BLOCK`` lanes, whose result does not depend on its lane
    (tests/test_kernel.py), is what makes it independent of how many draws share its kernel call
    (tests/test_sweep.py checks chunk sizes 1 to 256).
    """

    def run(*args):
        lanes = BLOCK if block is None else block
        size = jax.tree.leaves(args)[0].shape[0]
        padding = -size % lanes
        if padding:
            args = jax.tree.map(lambda leaf: jnp.concatenate([leaf, jnp.repeat(leaf[-1:], padding, axis=0)]), args)
        n_blocks = (size + padding) // lanes

        def one_block(block):
            # Batch-last code pairs a draw's scalars (B,) with its vectors (n, B) by broadcasting trailing
            # axes, which is rank promotion: allowed here whatever the caller's setting.
            with jax.numpy_rank_promotion("allow"):
                out = fn(*jax.tree.map(lambda leaf: jnp.moveaxis(leaf, 0, -1), block))
            return jax.tree.map(lambda leaf: jnp.moveaxis(leaf, -1, 0), out)

        blocks = jax.tree.map(lambda leaf: leaf.reshape(n_blocks, lanes, *leaf.shape[1:]), args)
        out = jax.lax.map(one_block, blocks)
        return jax.tree.map(lambda leaf: leaf.reshape(n_blocks * lanes, *leaf.shape[2:])[:size], out)

    return run
