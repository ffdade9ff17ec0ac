"""What a variable path of :class:`~sfpnet_jax.model.sfpnet.SFPNet` means, in one place.

The model's module names (:mod:`sfpnet_jax.model.sfpnet`) encode its structure: U-Net level
``l`` (0-based, the index into ``batch.levels``) lives under ``unet`` nested ``l`` times in
``u``; each level holds ``blocks`` (encoder residual stack, ``block{i}``), ``focalblk`` (the SFP
block, where ``cfg.unet_layers`` has one), ``conv`` (stride-2 down path to level ``l + 1``),
``deconv`` (inverse conv back from ``l + 1``) and ``blocks_tail`` (decoder residual stack);
``input_conv`` comes before the U-Net, ``output_layer`` and ``linear`` after it.

:func:`parse` turns a variable path (``params`` or ``batch_stats``; ``flax.traverse_util.
flatten_dict`` keys) into a :class:`VariablePath` that names its level, side, block index, SFP
part and focal level, layer kind and array layout; :attr:`VariablePath.path` builds it back, so
code that reads or writes the parameter tree (the official converter, parity checks, summaries,
visualisation, benchmarks) asks this module instead of parsing path strings itself.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Mapping, Sequence

from sfpnet_jax.model.config import SFPNetConfig

UNET = "unet"
NESTED = "u"
INPUT_CONV = "input_conv"
OUTPUT_LAYER = "output_layer"
LINEAR = "linear"
BLOCKS = "blocks"
FOCALBLK = "focalblk"
DOWN_PATH = "conv"
UP_PATH = "deconv"
BLOCKS_TAIL = "blocks_tail"
SFPM = "modulation"

LEVEL_MODULES = (BLOCKS, FOCALBLK, DOWN_PATH, UP_PATH, BLOCKS_TAIL)
"""The modules of one U-Net level, in the order the forward pass runs them."""
MODULES = (INPUT_CONV, *LEVEL_MODULES, OUTPUT_LAYER, LINEAR)

RESIDUAL_LAYERS = ("bn1", "conv1", "bn2", "conv2", "i_branch")
"""Layers of a :class:`~sfpnet_jax.model.sfpnet.ResidualBlock` (``i_branch``: the 1x1 shortcut
where the width changes)."""
SFP_PARTS = {"norm1": "norm", "norm2": "norm", "fc1": "mlp", "fc2": "mlp",
             "f": SFPM, "h": SFPM, "proj": SFPM, "ctx": SFPM, "ln": SFPM}
"""SFP-block layer -> the part it belongs to: the pre-norms, the MLP, or the SFPM
(``modulation``: ``f``, ``h``, ``proj`` and each focal level's ``ctx`` conv and ``ln``)."""

KINDS = {"input_conv": "subm", "conv1": "subm", "conv2": "subm", "i_branch": "subm",
         "h": "subm", "ctx": "subm", "down": "down", "up": "up",
         "fc1": "dense", "fc2": "dense", "f": "dense", "proj": "dense", "linear": "dense",
         "bn1": "bn", "bn2": "bn", "bn": "bn", "norm1": "ln", "norm2": "ln", "ln": "ln"}
"""Layer name -> what it computes: ``subm`` (submanifold sparse conv), ``down`` / ``up``
(stride-2 kernel-2 conv / its inverse), ``dense``, ``bn`` (BatchNorm), ``ln`` (LayerNorm)."""

LEAVES = {"subm": ("kernel", "bias"), "down": ("kernel",), "up": ("kernel",),
          "dense": ("kernel", "bias"), "bn": ("scale", "bias", "mean", "var"), "ln": ("scale", "bias")}
STATS_LEAVES = ("mean", "var")
"""BatchNorm leaves held in the ``batch_stats`` collection (the rest are ``params``)."""

_FIXED_KERNELS = {"input_conv": 3, "conv1": 3, "conv2": 3, "i_branch": 1, "h": 1, "down": 2, "up": 2}
_BLOCK = re.compile(r"block(\d+)")
_FOCAL = re.compile(r"focal_layers_(\d+)")


class UnknownPath(KeyError):
    """A path that is not a variable of SFPNet."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclasses.dataclass(frozen=True)
class VariablePath:
    """One variable of the model, by meaning.

    module: one of :data:`MODULES`. layer: the parameterised layer (a key of :data:`KINDS`;
    ``down`` / ``up`` are the kernels of ``conv`` / ``deconv``, ``bn`` their BatchNorm or the
    output layer's). leaf: ``kernel``, ``bias``, ``scale``, ``mean`` or ``var``.
    level: 0-based U-Net level (0 for ``input_conv`` and the head, which run on level 0).
    block: residual block index in ``blocks`` / ``blocks_tail``. part: SFP-block part
    (``norm``, ``mlp``, ``modulation``). focal_level: 0-based SFPM focal level of ``ctx``/``ln``.
    """

    module: str
    layer: str
    leaf: str
    level: int = 0
    block: int | None = None
    part: str | None = None
    focal_level: int | None = None

    def __post_init__(self):
        kind = KINDS.get(self.layer)
        ok = (self.module in MODULES and kind is not None and self.leaf in LEAVES[kind]
              and self.level >= 0 and (self.level == 0 or self.in_unet)
              and (self.block is not None) == (self.module in (BLOCKS, BLOCKS_TAIL))
              and (self.block is None or self.block >= 0)
              and (self.part is not None) == (self.module == FOCALBLK)
              and (self.focal_level is not None) == (self.layer in ("ctx", "ln"))
              and (self.focal_level is None or self.focal_level >= 0)
              and self.layer in _LAYERS_OF[self.module]
              and (self.part is None or SFP_PARTS[self.layer] == self.part))
        if not ok:
            raise UnknownPath(f"not a variable of SFPNet: {self!r}")

    @property
    def kind(self) -> str:
        """What the layer computes (see :data:`KINDS`)."""
        return KINDS[self.layer]

    @property
    def collection(self) -> str:
        """``batch_stats`` for BatchNorm running statistics, else ``params``."""
        return "batch_stats" if self.leaf in STATS_LEAVES else "params"

    @property
    def in_unet(self) -> bool:
        return self.module in LEVEL_MODULES

    @property
    def unet_level(self) -> int:
        """1-based U-Net level (the paper's and ``cfg.unet_layers``' numbering)."""
        return self.level + 1

    @property
    def side(self) -> str | None:
        """``encoder`` (``blocks``, ``focalblk``, ``conv``), ``decoder`` (``deconv``,
        ``blocks_tail``), None outside the U-Net."""
        if self.module in (BLOCKS, FOCALBLK, DOWN_PATH):
            return "encoder"
        if self.module in (UP_PATH, BLOCKS_TAIL):
            return "decoder"
        return None

    @property
    def input_level(self) -> int:
        """The level whose voxels this layer reads: the up path (its BatchNorm and inverse
        conv) reads the coarser level ``level + 1``."""
        return self.level + 1 if self.module == UP_PATH else self.level

    @property
    def layout(self) -> str:
        """``conv`` for sparse-conv kernels ``[volume, C_in, C_out]``, ``linear`` for Dense
        kernels ``[in, out]``, ``plain`` for vectors (biases, norms, statistics)."""
        if self.leaf != "kernel":
            return "plain"
        return "linear" if self.kind == "dense" else "conv"

    def kernel_size(self, cfg: SFPNetConfig) -> tuple[int, int, int] | None:
        """The sparse-conv kernel's size along the three coordinate axes (None: not a conv)."""
        if self.kind not in ("subm", "down", "up"):
            return None
        if self.layer == "ctx":
            return tuple(cfg.focal_kernels(self.level)[self.focal_level].size)
        k = _FIXED_KERNELS[self.layer]
        return (k, k, k)

    @property
    def module_path(self) -> tuple[str, ...]:
        """The Flax path of :attr:`module` (see :func:`module_path`)."""
        return module_path(self.module, self.level)

    @property
    def path(self) -> tuple[str, ...]:
        """The Flax path of this variable in its :attr:`collection`."""
        p = self.module_path
        if self.module in (BLOCKS, BLOCKS_TAIL):
            p += (f"block{self.block}", self.layer)
        elif self.module in (DOWN_PATH, UP_PATH):
            p += ("bn",) if self.layer == "bn" else ()
        elif self.module == FOCALBLK:
            if self.part == SFPM:
                p += (SFPM,)
                p += (f"focal_layers_{self.focal_level}", self.layer) if self.focal_level is not None \
                    else (self.layer,)
            else:
                p += (self.layer,)
            p += ("dense",) if self.kind == "dense" else ()
        elif self.module == OUTPUT_LAYER:
            p += ("bn",)
        elif self.module == LINEAR:
            p += ("dense",)
        return p + (self.leaf,)

    def __str__(self) -> str:
        return "/".join(self.path)


_LAYERS_OF = {INPUT_CONV: ("input_conv",), BLOCKS: RESIDUAL_LAYERS, BLOCKS_TAIL: RESIDUAL_LAYERS,
              FOCALBLK: tuple(SFP_PARTS), DOWN_PATH: ("bn", "down"), UP_PATH: ("bn", "up"),
              OUTPUT_LAYER: ("bn",), LINEAR: ("linear",)}


def _names(path: Sequence[Any]) -> list[str]:
    """Path entries as strings (``flatten_dict`` keys, or ``DictKey``s of ``tree_map_with_path``)."""
    return [str(getattr(p, "key", p)) for p in path]


def module_path(module: str, level: int = 0) -> tuple[str, ...]:
    """The Flax path of a module: ``("input_conv",)``, ``("unet", "u", ..., "focalblk")`` with
    ``level`` ``u``s, ..."""
    if module not in MODULES:
        raise UnknownPath(f"not a module of SFPNet: {module!r}")
    if module not in LEVEL_MODULES:
        if level != 0:
            raise UnknownPath(f"{module} runs on level 0, not {level}")
        return (module,)
    return (UNET,) + (NESTED,) * level + (module,)


def parse_module(path: Sequence[Any]) -> tuple[str, int]:
    """``(module, level)`` of a module path such as ``("unet", "u", "focalblk")``; the inverse of
    :func:`module_path`."""
    p = _names(path)
    if len(p) == 1 and p[0] in MODULES and p[0] not in LEVEL_MODULES:
        return p[0], 0
    level = _count_nested(p)
    if p[:1] == [UNET] and len(p) == level + 2 and p[-1] in LEVEL_MODULES:
        return p[-1], level
    raise UnknownPath(f"not a module of SFPNet: {'/'.join(p)}")


def module_output_level(module: str, level: int = 0) -> int:
    """The level of a module's output voxels: the down path (``conv``) of level ``l`` writes
    level ``l + 1``; every other module writes its own level."""
    return level + 1 if module == DOWN_PATH else level


def _count_nested(p: list[str]) -> int:
    n = 0
    while n + 1 < len(p) and p[n + 1] == NESTED:
        n += 1
    return n


def parse(path: Sequence[Any], collection: str | None = None) -> VariablePath:
    """The meaning of a variable path (without its collection; ``collection``, where given, is
    checked against the leaf). Raises :class:`UnknownPath` for anything the model does not have."""
    p = _names(path)
    try:
        v = _parse(p)
    except (IndexError, ValueError, UnknownPath):
        v = None
    if v is None or v.path != tuple(p) or (collection is not None and collection != v.collection):
        where = f"{collection}/" if collection else ""
        raise UnknownPath(f"not a variable of SFPNet: {where}{'/'.join(p)}")
    return v


def _parse(p: list[str]) -> VariablePath | None:
    leaf = p[-1]
    if p[0] == INPUT_CONV:
        return VariablePath(INPUT_CONV, "input_conv", leaf)
    if p[0] == OUTPUT_LAYER:
        return VariablePath(OUTPUT_LAYER, "bn", leaf)
    if p[0] == LINEAR:
        return VariablePath(LINEAR, "linear", leaf)
    if p[0] != UNET:
        return None
    level = _count_nested(p)
    module, rest = p[level + 1], p[level + 2:-1]
    if module in (BLOCKS, BLOCKS_TAIL):
        m = _BLOCK.fullmatch(rest[0])
        if not m or len(rest) != 2:
            return None
        return VariablePath(module, rest[1], leaf, level, block=int(m.group(1)))
    if module in (DOWN_PATH, UP_PATH):
        if rest == ["bn"]:
            return VariablePath(module, "bn", leaf, level)
        if not rest:      # the conv shares the path's scope (DownPath/UpPath: nn.share_scope)
            return VariablePath(module, "down" if module == DOWN_PATH else "up", leaf, level)
        return None
    if module == FOCALBLK:
        if rest[-1] == "dense":
            rest = rest[:-1]
        focal = None
        if rest[0] == SFPM:
            rest = rest[1:]
            if len(rest) == 2:
                m = _FOCAL.fullmatch(rest[0])
                if not m:
                    return None
                focal, rest = int(m.group(1)), rest[1:]
            if len(rest) != 1 or SFP_PARTS.get(rest[0]) != SFPM:
                return None
        elif len(rest) != 1 or SFP_PARTS.get(rest[0]) == SFPM:
            return None
        return VariablePath(FOCALBLK, rest[0], leaf, level, part=SFP_PARTS.get(rest[0]), focal_level=focal)
    return None


def variables(tree: Mapping[str, Any]) -> dict[tuple[str, ...], VariablePath]:
    """Every variable of a ``{'params': ..., 'batch_stats': ...}`` tree (or of one collection's
    tree, taken as ``params``): ``(collection, *path) -> VariablePath``."""
    from flax import traverse_util

    cols = {c: tree[c] for c in ("params", "batch_stats") if c in tree} or {"params": tree}
    return {(col, *path): parse(path, col)
            for col, t in cols.items() for path in traverse_util.flatten_dict(dict(t))}


def sfpm_path(level: int) -> tuple[str, ...]:
    """The Flax path of the SFPM at 0-based ``level`` (its intermediates ``gates`` and
    ``modulator`` are sown there)."""
    return module_path(FOCALBLK, level) + (SFPM,)


def lookup(tree: Mapping[str, Any], path: Sequence[str]) -> Any:
    """``tree[path[0]][path[1]]...``; KeyError names the whole path."""
    node = tree
    for i, k in enumerate(path):
        try:
            node = node[k]
        except (KeyError, TypeError):
            raise KeyError(f"{'/'.join(path[:i + 1])} not in the tree") from None
    return node
