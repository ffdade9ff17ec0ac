"""bfloat16 convolutions against one rounding of the float32 result, per lowering.

    python scripts/bench_precision.py [--voxels 20923] [--channels 128] [--kernel 3] [--json PATH]

A blob of voxels (a ball in a grid, as dense as a LiDAR surface patch), bf16-rounded inputs and
weights; the reference is the same convolution in float32 at ``highest`` precision on those
rounded values (their products are exact in float32). Reported per lowering: the relative L2
error of the bf16 output and of dW, divided by the error of rounding the reference to bf16 once
(1.0 is the best a bf16 result can be). ``bf16-sum`` is the lowering of old, products summed in
bfloat16, for comparison.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def blob(n: int, rng):
    """``n`` voxels of a dense ball (frame 0): [n, 4] int32 coordinates."""
    import numpy as np

    r = int(np.ceil((3 * n / (4 * np.pi)) ** (1 / 3))) + 2
    g = np.stack(np.meshgrid(*[np.arange(-r, r + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = g[np.argsort((g ** 2).sum(1) + rng.random(len(g)) * 1e-3)][:n]
    return np.concatenate([np.zeros((n, 1), np.int64), g - g.min(0)], 1).astype(np.int32)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--voxels", type=int, default=20923)
    ap.add_argument("--channels", type=int, default=128)
    ap.add_argument("--kernel", type=int, default=3)
    ap.add_argument("--impls", default="scan,flat,chunked,grouped")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from sfpnet_jax.sparse import ops, tables
    from sfpnet_jax.sparse.tables import KernelSpec

    rng = np.random.default_rng(0)
    spec = KernelSpec.cubic(args.kernel)
    coords = blob(args.voxels, rng)
    h = tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=256)
    rb = ops.Rulebook(jnp.asarray(h.in_rows), jnp.asarray(h.out_rows), jnp.asarray(h.kernel))
    c = args.channels
    bf = lambda a: jnp.asarray(a, jnp.float32).astype(jnp.bfloat16)
    x = bf(rng.standard_normal((len(coords), c)))
    w = bf(rng.standard_normal((spec.volume, c, c)) / np.sqrt(spec.volume * c))
    g = bf(rng.standard_normal((len(coords), c)))

    def conv_dw(x, w, g, impl, chunk_bytes=None):
        y, vjp = jax.vjp(lambda w: ops.subm_conv(x, w, rb, spec, impl=impl, chunk_bytes=chunk_bytes), w)
        return y, vjp(g.astype(y.dtype))[0]

    def rel(a, ref):
        a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
        return float(np.linalg.norm(a - ref) / np.linalg.norm(ref))

    with jax.default_matmul_precision("highest"):
        y_ref, dw_ref = jax.jit(lambda x, w, g: conv_dw(x, w, g, "flat"))(
            x.astype(jnp.float32), w.astype(jnp.float32), g.astype(jnp.float32))
    once_y, once_dw = rel(y_ref.astype(jnp.bfloat16), y_ref), rel(dw_ref.astype(jnp.bfloat16), dw_ref)

    def bf16_sum(x, w, g):
        """The old lowering: products summed in bfloat16 (flat, autodiff)."""
        def f(w):
            xg = jnp.concatenate([x, jnp.zeros((rb.tile, c), x.dtype)])[rb.in_rows]
            y = jnp.einsum("tnc,tcd->tnd", xg, w[rb.kernel])
            acc = jnp.concatenate([jnp.dot(x, w[spec.center]), jnp.zeros((rb.tile, c), x.dtype)])
            return acc.at[rb.out_rows.reshape(-1)].add(y.reshape(-1, c))[: x.shape[0]]
        y, vjp = jax.vjp(f, w)
        return y, vjp(g)[0]

    rows = []
    for impl in [s for s in args.impls.split(",") if s] + ["bf16-sum"]:
        if impl == "bf16-sum":
            y, dw = jax.jit(bf16_sum)(x, w, g)
        else:
            chunk = 64 << 20 if impl in ("chunked", "grouped") else None
            y, dw = jax.jit(lambda x, w, g: conv_dw(x, w, g, impl, chunk))(x, w.astype(jnp.float32), g)
        rows.append({"impl": impl, "output_ratio": rel(y, y_ref) / once_y, "dw_ratio": rel(dw, dw_ref) / once_dw,
                     "dw_dtype": str(dw.dtype)})
    print(f"{len(coords)} voxels, C = D = {c}, kernel {spec.name}, {int(np.asarray(h.kernel).size)} tiles; "
          f"one bf16 rounding: output {once_y:.2e}, dW {once_dw:.2e}")
    print("| lowering | output error / one rounding | dW error / one rounding | dW dtype |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['impl']} | {r['output_ratio']:.2f} | {r['dw_ratio']:.2f} | {r['dw_dtype']} |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"voxels": len(coords), "channels": c, "kernel": spec.name,
                                                       "one_rounding": {"output": once_y, "dw": once_dw},
                                                       "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    from sfpnet_jax.cli import run

    sys.exit(run(main))
