"""Structural invariants the CPU ("scan") lowering relies on for speed (no timings here):

* no temporary proportional to the number of pairs (only tile-sized loop state);
* no per-tile fusion inside the tile loops is split across threads by XLA:CPU
  (``outer_dimension_partitions``), which cost 1.5x on 2 cores;
* the fused-centre submanifold path agrees with the generic path and the "flat" lowering,
  under jit, grad and vmap, with capacity padding rows full of garbage.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.sparse import ops, tables
from sfpnet_jax.sparse.tables import KernelSpec


def _frame(rng, n=600, grid=14):
    cells = np.sort(rng.choice(grid**3, n, replace=False))
    c = np.stack(np.unravel_index(cells, (grid,) * 3), 1)
    return np.concatenate([np.zeros((n, 1)), c], 1).astype(np.int32)


def _rulebook(h, n, cap):
    """Re-home the sentinels to a capacity ``cap`` >= n (as the batcher does)."""
    pos = np.arange(h.in_rows.shape[1])
    ir = np.where(h.in_rows >= n, cap + pos, h.in_rows)
    orr = np.where(h.out_rows >= n, cap + pos, h.out_rows)
    return ops.Rulebook(jnp.asarray(ir, jnp.int32), jnp.asarray(orr, jnp.int32), jnp.asarray(h.kernel))


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(0)
    coords = _frame(rng)
    n, cap, c = coords.shape[0], 640, 8
    spec = KernelSpec.cubic(5)
    h = tables.subm_rulebook(tables.neighbor_table(coords, spec), spec, tile=32)
    x = np.zeros((cap, c), np.float32)
    x[:n] = rng.standard_normal((n, c))
    x[n:] = 1e6                                            # garbage in padding rows
    w = (rng.standard_normal((spec.volume, c, c)) * 0.1).astype(np.float32)
    g = rng.standard_normal((cap, c)).astype(np.float32)
    return dict(n=n, cap=cap, spec=spec, h=h, rb=_rulebook(h, n, cap),
                x=jnp.asarray(x), w=jnp.asarray(w), g=jnp.asarray(g))


def _fwd_bwd(impl, case, fused=True):
    rb, spec, n = case["rb"], case["spec"], case["n"]

    def f(x, w):
        if fused:
            y = ops.subm_conv(x, w, rb, spec, impl=impl)
        else:
            y = jnp.dot(x, w[spec.center]) + ops.sparse_conv(x, w, rb, x.shape[0], impl=impl)
        return y

    def run(x, w, g):
        y, vjp = jax.vjp(f, x, w)
        dx, dw = vjp(g.at[n:].set(0.0))
        return y[:n], dx[:n], dw

    return jax.jit(run)


def test_scan_fused_centre_matches_generic_and_flat(case):
    args = (case["x"], case["w"], case["g"])
    ref = _fwd_bwd("flat", case, fused=False)(*args)
    for impl, fused in (("scan", True), ("scan", False), ("flat", True)):
        out = _fwd_bwd(impl, case, fused)(*args)
        for a, b in zip(out, ref):
            scale = max(1.0, float(jnp.abs(b).max()))
            assert float(jnp.abs(a - b).max()) / scale < 1e-5, (impl, fused)
            assert bool(jnp.isfinite(a).all())


def test_scan_vmap_shared_rulebook(case):
    rb, spec, n = case["rb"], case["spec"], case["n"]
    xb = jnp.stack([case["x"], 0.5 * case["x"]])
    wb = jnp.stack([case["w"], -case["w"]])

    def loss(x, w):
        return (ops.subm_conv(x, w, rb, spec, impl="scan")[:n] ** 2).sum()

    gb = jax.jit(jax.vmap(jax.grad(loss, (0, 1))))(xb, wb)
    for b in range(2):
        gs = jax.grad(loss, (0, 1))(xb[b], wb[b])
        for a, r in zip((gb[0][b], gb[1][b]), gs):
            assert float(jnp.abs(a - r).max()) <= 1e-5 * max(1.0, float(jnp.abs(r).max()))


def test_scan_has_no_pair_sized_temporaries(case):
    """Temporaries stay O(rows x C + tile), never O(pairs x C)."""
    x, w, g, h = case["x"], case["w"], case["g"], case["h"]
    run = _fwd_bwd("scan", case)
    mem = run.lower(x, w, g).compile().memory_analysis()
    if mem is None:
        pytest.skip("no memory analysis on this backend")
    pairs_bytes = h.in_rows.size * x.shape[1] * 4
    rows_bytes = x.shape[0] * x.shape[1] * 4
    assert mem.temp_size_in_bytes < max(pairs_bytes // 2, 12 * rows_bytes + w.size * 8), (
        mem.temp_size_in_bytes, pairs_bytes)


def test_scan_loop_bodies_are_not_thread_split(case):
    """Per-tile fusions inside the while bodies must not carry outer_dimension_partitions."""
    if jax.default_backend() != "cpu":
        pytest.skip("XLA:CPU specific")
    text = _fwd_bwd("scan", case).lower(case["x"], case["w"], case["g"]).compile().as_text()
    bodies = set(re.findall(r"body=%([\w.\-]+)", text))
    assert bodies, "expected while loops in the scan lowering"
    comps = re.split(r"\n(?=\S)", text)
    seen, annotated = set(), 0
    for comp in comps:
        name = re.match(r"%?([\w.\-]+)", comp.strip())
        if name and name.group(1) in bodies:
            seen.add(name.group(1))
            for line in comp.split("\n"):
                annotated += 'outer_dimension_partitions"' in line
                # the scatter-add into the accumulator may be split (harmless, measured); the
                # gathers and matmuls must not be
                if re.search(r'outer_dimension_partitions":\["\d', line):
                    assert "scatter" in line.split("=")[0], line[:300]
    # the greps above found what they look for (else a renamed computation or attribute in a
    # new XLA would pass this test without checking anything): every loop body's computation,
    # and the partition attribute on the bodies' fusions (XLA:CPU writes it, empty when unsplit)
    assert seen == bodies, f"loop bodies {sorted(bodies - seen)} not found as computations in the HLO text"
    assert annotated, "no fusion in the loop bodies carries outer_dimension_partitions: update the grep"


def test_scan_loop_dots_do_not_contract_over_rows(case):
    """Every dot in the tile loops is row-major (lhs contracting dim 1): XLA:CPU runs a dot that
    contracts over the rows of both operands (x_tile^T @ g_tile as written) at about half speed,
    so the weight gradient transposes its tile first (optimization_barrier)."""
    if jax.default_backend() != "cpu":
        pytest.skip("XLA:CPU specific")
    text = _fwd_bwd("scan", case).lower(case["x"], case["w"], case["g"]).compile().as_text()
    dots = 0
    for line in text.split("\n"):
        # dots live in their own (fusion) computations; the metadata names the loop they came from
        if " dot(" in line and "/while/body/" in line:
            dots += 1
            assert "lhs_contracting_dims={1}" in line, line[:300]
    assert dots >= 3, "expected the forward, dx and dW tile dots in the loops"
