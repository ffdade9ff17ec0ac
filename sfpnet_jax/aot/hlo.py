"""Kernel launches of a compiled XLA:GPU program, counted from its optimized HLO text.

After XLA:GPU's fusion passes every kernel of a program is a ``fusion`` or a ``custom-call``
(cuBLAS/cuDNN) instruction; a ``while`` runs its condition and body once per iteration, a
``conditional`` one branch. So the launches of one execution are the fusions and custom calls
of the entry computation, with each while loop's body (and condition) counted ``known_trip_count``
times (XLA records it in the loop's ``backend_config``), a conditional counted by its largest
branch, and ``call``s followed into. Loops without a known trip count are counted once and
reported (``unknown_trip_loops``). Fusion bodies are not followed: a fusion is one kernel.
"""

from __future__ import annotations

import dataclasses
import functools
import re

_COMPUTATION = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s*\(.*\)\s*->\s*.*\{\s*$")
_LHS = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*")
_OP = re.compile(r"\s*([\w\-]+)\(")
_TRIP = re.compile(r'"known_trip_count"\s*:\s*\{\s*"n"\s*:\s*"(\d+)"')
_BODY = re.compile(r"\bbody=%?([\w.\-]+)")
_COND = re.compile(r"\bcondition=%?([\w.\-]+)")
_BRANCHES = re.compile(r"\bbranch_computations=\{([^}]*)\}")
_TRUE_FALSE = re.compile(r"\b(?:true|false)_computation=%?([\w.\-]+)")
_TO_APPLY = re.compile(r"\bto_apply=%?([\w.\-]+)")
_KERNEL_OPS = ("fusion", "custom-call")


@dataclasses.dataclass(frozen=True)
class LaunchCount:
    """Per execution of the program: kernels launched, while-loop iterations run (all loops,
    nested ones times their parents'), the loops and fusions in the text, loops of unknown
    trip count (each counted as one iteration)."""

    kernels: int
    loop_iterations: int
    while_loops: int
    fusions: int
    unknown_trip_loops: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _opcode(line: str) -> str | None:
    """The opcode of an HLO instruction line (``%x = TYPE op(...), ...``), else None."""
    m = _LHS.match(line)
    if not m:
        return None
    rest = line[m.end():]
    if rest.startswith("("):                      # tuple type: skip to its closing paren
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                rest = rest[i + 1:]
                break
    else:
        rest = rest.split(" ", 1)[1] if " " in rest else ""
    op = _OP.match(rest)
    return op.group(1) if op else None


def _split(hlo_text: str) -> tuple[dict[str, list[str]], str]:
    comps: dict[str, list[str]] = {}
    entry, current = "", None
    for line in hlo_text.splitlines():
        m = _COMPUTATION.match(line)
        if m:
            current = m.group(2)
            comps[current] = []
            if m.group(1):
                entry = current
            continue
        if current is not None:
            if line.startswith("}"):
                current = None
            else:
                comps[current].append(line)
    if not entry:
        raise ValueError("no ENTRY computation in the HLO text")
    return comps, entry


def count_launches(hlo_text: str) -> LaunchCount:
    """Kernel launches and loop iterations of one execution of ``hlo_text`` (the output of
    ``compiled.as_text()`` for XLA:GPU)."""
    comps, entry = _split(hlo_text)
    unknown = [0]

    @functools.lru_cache(maxsize=None)
    def walk(name: str) -> tuple[int, int]:          # (kernels, loop iterations)
        kernels = iters = 0
        for line in comps.get(name, ()):
            op = _opcode(line)
            if op in _KERNEL_OPS:
                kernels += 1
            elif op == "while":
                t = _TRIP.search(line)
                trips = int(t.group(1)) if t else 1
                if not t:
                    unknown[0] += 1
                bk, bi = walk(_BODY.search(line).group(1))
                ck, ci = walk(_COND.search(line).group(1))
                kernels += trips * bk + (trips + 1) * ck
                iters += trips + trips * bi
            elif op == "conditional":
                b = _BRANCHES.search(line)
                names = ([s.strip().lstrip("%") for s in b.group(1).split(",")] if b
                         else _TRUE_FALSE.findall(line))
                sub = [walk(n) for n in names if n]
                if sub:
                    kernels += max(k for k, _ in sub)
                    iters += max(i for _, i in sub)
            elif op in ("call", "async-start"):
                a = _TO_APPLY.search(line)
                if a:
                    k, i = walk(a.group(1))
                    kernels, iters = kernels + k, iters + i
        return kernels, iters

    kernels, iters = walk(entry)
    ops = [_opcode(line) for lines in comps.values() for line in lines]
    return LaunchCount(kernels=kernels, loop_iterations=iters, while_loops=ops.count("while"),
                       fusions=ops.count("fusion"), unknown_trip_loops=unknown[0])
