"""The deployment runtime: segment LiDAR frames with an exported SFPNet.

    seg = Segmenter.load("export/")            # meta.json + one jax.export program per bucket
    labels = seg.segment(points)               # points [P, 3 + F] -> labels [P] int32
    labels, probs = seg.segment(points, return_probs=True)
    for labels in seg.segment_stream(frames):  # host work of frame i+1 overlaps frame i
        ...

Needs NumPy, JAX and the library's host code only (:mod:`sfpnet_jax.deploy.host`): neither
Flax, nor the model, nor the config system (ml_collections), nor orbax is imported.
"""

from __future__ import annotations

import concurrent.futures
import json
import pathlib
import time
from typing import Any, Iterable, Iterator, Sequence

import jax
import numpy as np

from sfpnet_jax.deploy.host import (Bucket, Layout, Prepared, choose_bucket, pack, prepare)
from sfpnet_jax.errors import UserInputError

FORMAT = "sfpnet-jax-export"
FORMAT_VERSION = 1
META_FILE = "meta.json"
_REQUIRED = ("format", "format_version", "class_names", "voxel_size", "point_range",
             "input_channels", "layout", "buckets")

__all__ = ["ExportError", "Segmenter", "FORMAT", "FORMAT_VERSION", "META_FILE"]


class ExportError(UserInputError):
    """An export folder that cannot be loaded (missing, truncated, another format version)."""


def _read_meta(root: pathlib.Path) -> dict:
    if not root.is_dir():
        raise ExportError(f"{root}: no such export folder")
    path = root / META_FILE
    if not path.is_file():
        raise ExportError(f"{path}: missing (not an export folder; write one with "
                          "python -m experiments.export)")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ExportError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ExportError(f"{path}: not an SFPNet export (format {meta.get('format') if isinstance(meta, dict) else None!r}, "
                          f"expected {FORMAT!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ExportError(f"{path}: format version {meta.get('format_version')!r}, this runtime reads "
                          f"version {FORMAT_VERSION}; re-export the model with this package")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise ExportError(f"{path}: missing field(s) {', '.join(missing)}")
    return meta


def _use_compile_cache(root: pathlib.Path, cache: str | bool) -> None:
    """Point JAX's persistent compilation cache at ``root/xla_cache`` (or ``cache``) unless the
    process configured one already."""
    if cache is False or jax.config.jax_compilation_cache_dir:
        return
    folder = root / "xla_cache" if cache is True else pathlib.Path(cache)
    try:
        folder.mkdir(exist_ok=True)
    except OSError:
        return                  # a read-only export folder: compile on every start
    jax.config.update("jax_compilation_cache_dir", str(folder))


class Segmenter:
    """An exported SFPNet, ready to segment frames (see the module doc)."""

    def __init__(self, root: pathlib.Path, meta: dict, programs: dict[str, Any],
                 calls: dict[str, Any] | None = None, backend: str = "jax"):
        self.root = root
        self.meta = meta
        self.layout = Layout.from_json(meta["layout"])
        self.buckets = [Bucket.from_json(b) for b in meta["buckets"]]
        self.class_names: tuple[str, ...] = tuple(meta["class_names"])
        self.voxel_size = float(meta["voxel_size"])
        self.point_range = tuple(meta["point_range"]) if meta["point_range"] else None
        self.input_channels = int(meta["input_channels"])
        self.backend = backend
        self._exported = programs
        self._calls = calls if calls is not None else {name: jax.jit(exp.call) for name, exp in programs.items()}
        self.load_seconds = 0.0

    @classmethod
    def load(cls, path: str | pathlib.Path, *, backend: str = "jax",
             threads: int = 1, compile_cache: str | bool = True,
             allow_inexact_threads: bool = False) -> "Segmenter":
        """Read ``meta.json`` and deserialize every bucket's program (:class:`ExportError`
        naming the file when anything is missing, truncated or of another version).

        ``backend="onnxruntime"`` runs the ``bucket_<i>.onnx`` models instead (exported with
        ``--format=jax,onnx``) on onnxruntime's CPU provider with ``threads`` intra-op threads:
        1 only, unless ``allow_inexact_threads`` (measured with onnxruntime 1.32 on the default
        model: with 2 threads the logits change from run to run, 3e-7 to 1.8e-2 relative off
        the jax program over 6 runs; 1 thread: 2.7e-7 every run; docs/deploy.md).

        ``compile_cache``: XLA compiles each bucket's program on its first call (tens of seconds
        for the paper configuration); with ``True`` (default) the compiled programs are kept in
        JAX's persistent compilation cache under ``DIR/xla_cache`` (where the process has not
        configured its own cache), so later starts skip the compile; a path: that folder;
        ``False``: no cache. :meth:`warmup` compiles every bucket ahead of the first frame."""
        t0 = time.perf_counter()
        root = pathlib.Path(path)
        meta = _read_meta(root)
        if backend == "onnxruntime":
            if int(threads) != 1 and not allow_inexact_threads:
                raise UserInputError(f"threads={threads}: onnxruntime with more than one thread gave "
                                     "run-to-run different logits (up to 1.8e-2 relative, measured on "
                                     "the default model); use threads=1 (or allow_inexact_threads=True)")
            seg = cls._load_onnx(root, meta, threads)
            seg.load_seconds = time.perf_counter() - t0
            return seg
        if backend != "jax":
            raise ExportError(f"backend must be 'jax' or 'onnxruntime', got {backend!r}")
        _use_compile_cache(root, compile_cache)
        backend = jax.default_backend()
        programs = {}
        for entry in meta["buckets"]:
            file = root / str(entry.get("file", ""))
            if not file.is_file():
                raise ExportError(f"{file}: missing (listed in {root / META_FILE})")
            data = file.read_bytes()
            if "bytes" in entry and len(data) != int(entry["bytes"]):
                raise ExportError(f"{file}: {len(data)} bytes, {root / META_FILE} says "
                                  f"{entry['bytes']} (truncated or replaced)")
            try:
                exp = jax.export.deserialize(bytearray(data))
            except Exception as e:  # noqa: BLE001  (flatbuffer / MLIR errors of a corrupt file)
                raise ExportError(f"{file}: not a readable jax.export program "
                                  f"({type(e).__name__}: {str(e)[:200]})") from None
            plats = [p.lower() for p in exp.platforms]
            if backend not in plats:
                raise ExportError(f"{file}: exported for {', '.join(plats)}, this process runs "
                                  f"on {backend}")
            programs[str(entry["name"])] = exp
        if not programs:
            raise ExportError(f"{root / META_FILE}: lists no buckets")
        seg = cls(root, meta, programs)
        seg.load_seconds = time.perf_counter() - t0
        return seg

    def warmup(self) -> float:
        """Compile every bucket's program now (filling the compile cache); seconds taken."""
        t0 = time.perf_counter()
        for name, exp in self._exported.items():
            self._calls[name].lower(*exp.in_avals).compile()
        return time.perf_counter() - t0

    @classmethod
    def _load_onnx(cls, root: pathlib.Path, meta: dict, threads: int | None) -> "Segmenter":
        try:
            import onnxruntime as ort  # noqa: PLC0415  (optional extra)
        except ImportError:
            raise ExportError("backend='onnxruntime' needs onnxruntime (pip install 'sfpnet-jax[onnx]')") from None
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        calls = {}
        for entry in meta["buckets"]:
            if not entry.get("onnx_file"):
                raise ExportError(f"{root / META_FILE}: bucket {entry.get('name')} has no ONNX model "
                                  "(export with --format=jax,onnx)")
            file = root / entry["onnx_file"]
            if not file.is_file():
                raise ExportError(f"{file}: missing (listed in {root / META_FILE})")
            try:
                sess = ort.InferenceSession(str(file), sess_options=opts, providers=["CPUExecutionProvider"])
            except Exception as e:  # noqa: BLE001  (onnxruntime's errors of a corrupt file)
                raise ExportError(f"{file}: not a loadable ONNX model ({str(e)[:200]})") from None
            names = [i.name for i in sess.get_inputs()]
            calls[str(entry["name"])] = (lambda s, n: lambda *xs: tuple(s.run(None, dict(zip(n, xs)))))(sess, names)
        return cls(root, meta, {}, calls=calls, backend="onnxruntime")

    # ------------------------------------------------------------------------------------------

    def prepare(self, points: np.ndarray, name: str = "frame") -> tuple[Prepared, Bucket, list[np.ndarray]]:
        """Host work of one frame: voxelize, tables, the bucket and its padded inputs."""
        prep = prepare(points, self.layout, voxel_size=self.voxel_size,
                       point_range=self.point_range, where=name)
        bucket = choose_bucket(prep, self.buckets, self.layout)
        return prep, bucket, pack(prep, bucket, self.layout)

    def run(self, bucket: Bucket, inputs: Sequence[np.ndarray]) -> tuple[jax.Array, jax.Array]:
        """Dispatch the program of ``bucket`` (asynchronously): ``(voxel logits, point labels)``."""
        return self._calls[bucket.name](*inputs)

    def _finish(self, prep: Prepared, outputs, return_probs: bool):
        logits, labels = outputs
        labels = np.asarray(labels)[:prep.num_points]
        if not return_probs:
            return labels
        z = np.asarray(logits)[:prep.voxels[0]].astype(np.float32)
        z = np.exp(z - z.max(-1, keepdims=True))
        probs = z / z.sum(-1, keepdims=True)
        return labels, probs[prep.point_voxel]

    def segment(self, points: np.ndarray, *, return_probs: bool = False, name: str = "frame"):
        """``labels [P]`` int32 of ``points [P, input_channels]`` (xyz first); with
        ``return_probs`` also the per-point class probabilities ``[P, K]``."""
        prep, bucket, inputs = self.prepare(points, name)
        return self._finish(prep, self.run(bucket, inputs), return_probs)

    def segment_stream(self, frames: Iterable, *, return_probs: bool = False,
                       prefetch: int = 1) -> Iterator:
        """Segment ``frames`` (arrays, or ``(name, array)`` pairs) in order, preparing the
        next ``prefetch`` frames on a host thread while the current one runs."""
        it = iter(frames)

        def named(i, item):
            if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
                return item
            return f"frame {i}", item

        with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
            pending: list = []
            index = 0

            def submit() -> bool:
                nonlocal index
                try:
                    item = next(it)
                except StopIteration:
                    return False
                name, pts = named(index, item)
                index += 1
                pending.append(pool.submit(self.prepare, pts, name))
                return True

            for _ in range(1 + max(0, int(prefetch))):
                if not submit():
                    break
            while pending:
                prep, bucket, inputs = pending.pop(0).result()
                outputs = self.run(bucket, inputs)
                submit()               # the next frame's host work overlaps this frame's run
                yield self._finish(prep, outputs, return_probs)

    def __repr__(self) -> str:
        caps = ", ".join(str(b.voxels[0]) for b in self.buckets)
        return (f"Segmenter({self.root}, {len(self.class_names)} classes, voxel {self.voxel_size} m, "
                f"buckets of {caps} voxels)")
