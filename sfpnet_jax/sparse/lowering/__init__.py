"""The lowerings of the sparse convolution, one module each, behind the selection of
:mod:`sfpnet_jax.sparse.ops` (which callers use; nothing here is called directly):

* :mod:`~.scan`: a ``lax.scan``/``fori_loop`` over real sub-tiles with a hand-written backward
  (the CPU default);
* :mod:`~.flat`: all tiles at once under plain autodiff;
* :mod:`~.chunked`: a custom VJP over chunks of tiles bounded by ``chunk_bytes`` (the
  accelerator default);
* :mod:`~.grouped`: :mod:`~.chunked` with ``lax.ragged_dot`` products over tiles sorted by
  kernel offset;

and :mod:`~.common`, what they share (row gathers and scatters, accumulation dtype, scheduling
anchors, ``shard_map`` varying-axis casts).

This file names the lowerings and imports nothing else (the model config reads :data:`IMPLS`
without JAX, as the deployment runtime needs).
"""

# The concrete lowerings (a module each) ...
LOWERINGS: tuple[str, ...] = ("scan", "flat", "chunked", "grouped")
# ... and every name a caller may pass: "accelerator" is ops.ACCELERATOR_IMPL, "auto" the
# environment or backend's choice (sfpnet_jax.sparse.ops.resolve_impl). The one list of lowering
# names: ops.IMPLS, model.config.CONV_IMPLS and deploy.export's are this tuple.
IMPLS: tuple[str, ...] = LOWERINGS + ("accelerator", "auto")
