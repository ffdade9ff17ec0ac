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
import dataclasses
import hashlib
import json
import pathlib
import platform
import time
import warnings
from typing import Any, Iterable, Iterator, Sequence

import jax
import numpy as np

from sfpnet_jax.deploy.host import (DEVICE_TABLES, TABLES, Bucket, BucketError, Layout, Prepared,
                                    PreparedPoints, PreparedVoxels, choose_bucket, needs_overflow,
                                    pack, pack_points, pack_voxels, prepare, prepare_points,
                                    prepare_raw)
from sfpnet_jax.errors import UserInputError

FORMAT = "sfpnet-jax-export"
FORMAT_VERSION = 3
READS_VERSIONS = (1, 2, 3)
"""Version 3: ``meta.json`` records the sha256 of every program (checked on load), of the
weights and of the ONNX models (and of their external data files, ``onnx_data_file``, where
the export wrote the weights apart: the default since the ONNX models reached protobuf's 2 GiB
cap; a model in one file is still read); version 2 (still read): the weights are arguments of every
program, stored once in ``weights.npz``; version 1 (still read): the weights are constants
inside each program."""
META_FILE = "meta.json"
WEIGHTS_FILE = "weights.npz"
AOT_DIR = "aot"
"""Compiled executables of the buckets for one kind of machine (``Segmenter.warmup(save=True)``,
which ``experiments.export --precompile`` runs): ``aot/<bucket>-<key>.xla``, each listed with its
sha256 in ``meta.json["executables"]``. Loading one unpickles it (code runs), so
``Segmenter.load`` reads them only with ``trust_executables=True``."""
_REQUIRED = ("format", "format_version", "class_names", "voxel_size", "point_range",
             "input_channels", "layout", "buckets")

__all__ = ["ExportError", "Segmenter", "SkippedFrame", "FORMAT", "FORMAT_VERSION", "META_FILE", "WEIGHTS_FILE",
           "canonical_platform", "process_platform", "check_platform"]


class ExportError(UserInputError):
    """An export folder that cannot be loaded (missing, truncated, another format version), or
    an export that cannot be written as asked (a platform's lowering failed)."""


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
        found = meta.get("format") if isinstance(meta, dict) else None
        raise ExportError(f"{path}: not an SFPNet export (format {found!r}, "
                          f"expected {FORMAT!r})")
    version = meta.get("format_version")
    if isinstance(version, bool) or version not in READS_VERSIONS:
        raise ExportError(f"{path}: format version {version!r}, this runtime reads version "
                          f"{', '.join(map(str, READS_VERSIONS[:-1]))} and {READS_VERSIONS[-1]}; "
                          "re-export the model with this package")
    if version >= 2 and not isinstance(meta.get("weights"), dict):
        raise ExportError(f"{path}: missing field weights (format version {version})")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise ExportError(f"{path}: missing field(s) {', '.join(missing)}")
    _check_fields(path, meta)
    return meta


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_sha256(x: Any) -> bool:
    return isinstance(x, str) and len(x) == 64 and all(c in "0123456789abcdef" for c in x)


def _check_fields(path: pathlib.Path, meta: dict) -> None:
    """:class:`ExportError` naming ``path`` and the field (``buckets[1].voxels``) where a
    nested field of ``meta`` has the wrong type or shape, instead of a ``KeyError`` or
    ``TypeError`` from deep inside the runtime."""

    def bad(field: str, why: str) -> ExportError:
        return ExportError(f"{path}: field {field}: {why}")

    names = meta["class_names"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise bad("class_names", "expected a non-empty list of strings")
    if not _is_number(meta["voxel_size"]) or not meta["voxel_size"] > 0:
        raise bad("voxel_size", f"expected a positive number, got {meta['voxel_size']!r}")
    pr = meta["point_range"]
    if pr is not None and not (isinstance(pr, list) and len(pr) == 6 and all(map(_is_number, pr))):
        raise bad("point_range", f"expected null or 6 numbers, got {pr!r}")
    if not _is_int(meta["input_channels"]) or meta["input_channels"] < 3:
        raise bad("input_channels", f"expected an integer >= 3 (xyz first), got {meta['input_channels']!r}")
    if meta.get("tables", "host") not in TABLES:
        raise bad("tables", f"expected one of {', '.join(TABLES)}, got {meta.get('tables')!r}")
    try:
        layout = Layout.from_json(meta["layout"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise bad("layout", f"not an input layout ({type(e).__name__}: {e})") from None
    buckets = meta["buckets"]
    if not isinstance(buckets, list) or not buckets:
        raise bad("buckets", "expected a non-empty list")
    digests = meta["format_version"] >= 3
    for i, entry in enumerate(buckets):
        where = f"buckets[{i}]"
        if not isinstance(entry, dict):
            raise bad(where, f"expected an object, got {type(entry).__name__}")
        try:
            b = Bucket.from_json(entry)
        except (KeyError, TypeError, ValueError) as e:
            raise bad(where, f"not a bucket ({type(e).__name__}: {e})") from None
        if len(b.voxels) != layout.num_levels or len(b.tiles) != len(layout.rulebook_names()):
            raise bad(where, f"{len(b.voxels)} levels and {len(b.tiles)} rulebooks, the layout has "
                      f"{layout.num_levels} and {len(layout.rulebook_names())}")
        if min(b.voxels + b.tiles + (b.points,)) < 1:
            raise bad(where, "capacities must be positive")
        if "file" in entry and not isinstance(entry["file"], str):
            raise bad(f"{where}.file", f"expected a file name, got {entry['file']!r}")
        if "bytes" in entry and not _is_int(entry["bytes"]):
            raise bad(f"{where}.bytes", f"expected an integer, got {entry['bytes']!r}")
        if "sha256" in entry or digests:
            if not _is_sha256(entry.get("sha256")):
                raise bad(f"{where}.sha256", f"expected 64 hex digits, got {entry.get('sha256')!r}")
        for key in ("onnx_file", "onnx_data_file"):
            if key in entry and not isinstance(entry[key], str):
                raise bad(f"{where}.{key}", f"expected a file name, got {entry[key]!r}")
        if "onnx_data_file" in entry and not _is_sha256(entry.get("onnx_data_sha256")):
            raise bad(f"{where}.onnx_data_sha256", f"expected 64 hex digits, got {entry.get('onnx_data_sha256')!r}")
    weights = meta.get("weights")
    if weights is not None:
        if not isinstance(weights, dict):
            raise bad("weights", f"expected an object, got {type(weights).__name__}")
        if "file" in weights and not isinstance(weights["file"], str):
            raise bad("weights.file", f"expected a file name, got {weights['file']!r}")
        for key in ("bytes", "arrays"):
            if key in weights and not _is_int(weights[key]):
                raise bad(f"weights.{key}", f"expected an integer, got {weights[key]!r}")
        keys = weights.get("keys")
        if keys is not None and not (isinstance(keys, list) and all(isinstance(k, str) for k in keys)):
            raise bad("weights.keys", "expected a list of array names")
    executables = meta.get("executables")
    if executables is not None:
        if not isinstance(executables, dict):
            raise bad("executables", f"expected an object, got {type(executables).__name__}")
        for name, entry in executables.items():
            if not isinstance(entry, dict) or not _is_sha256(entry.get("sha256")):
                raise bad(f"executables[{name!r}]", "expected an object with a sha256 of 64 hex digits")


_PLATFORM_ALIASES = {"gpu": ("cuda", "rocm", "oneapi")}
"""JAX's platform aliases: ``jax.default_backend()`` says ``gpu`` on NVIDIA and AMD GPUs, while
an exported program names the concrete platform it was lowered for (``cuda``, ``rocm``)."""


def canonical_platform(name: str, present: Iterable[str] = ()) -> str:
    """The concrete platform name of ``name`` as ``jax.export`` writes it (lower case; an alias
    such as ``gpu`` becomes the first of its platforms among ``present``, the backends this
    process has, as ``jax.export.default_export_platform`` does)."""
    name = str(name).lower()
    choices = _PLATFORM_ALIASES.get(name)
    if choices is None:
        return name
    present = {str(p).lower() for p in present}
    for p in choices:
        if p in present:
            return p
    raise ExportError(f"platform {name!r}: none of {', '.join(choices)} among this process's "
                      f"backends ({', '.join(sorted(present)) or 'none'})")


def process_platform() -> str:
    """The platform this process runs programs on, by JAX's canonical names (``cpu``, ``cuda``,
    ``rocm``, ``tpu``): ``jax.export.default_export_platform()``, i.e. :func:`canonical_platform`
    of ``jax.default_backend()`` among the process's backends."""
    return str(jax.export.default_export_platform()).lower()


def check_platform(file: pathlib.Path | str, program_platforms: Iterable[str], platform: str) -> None:
    """:class:`ExportError` naming ``file`` unless the program holds a lowering for ``platform``
    (a canonical name, :func:`process_platform`; ``jax.export`` lists canonical names too)."""
    plats = [str(p).lower() for p in program_platforms]
    if platform not in plats:
        raise ExportError(f"{file}: exported for {', '.join(plats)}, this process runs on "
                          f"{platform} (re-export with --platforms including {platform})")


def _read_weights(root: pathlib.Path, meta: dict) -> list[np.ndarray]:
    """The weight arrays of a version-2 export (``weights.npz``), in argument order."""
    entry = meta.get("weights")
    if not entry:
        return []
    file = root / str(entry.get("file", WEIGHTS_FILE))
    if not file.is_file():
        raise ExportError(f"{file}: missing (listed in {root / META_FILE})")
    if "bytes" in entry and file.stat().st_size != int(entry["bytes"]):
        raise ExportError(f"{file}: {file.stat().st_size} bytes, {root / META_FILE} says "
                          f"{entry['bytes']} (truncated or replaced)")
    keys = list(entry.get("keys") or [f"w{i:04d}" for i in range(int(entry.get("arrays", 0)))])
    try:
        with np.load(file, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise ExportError(f"{file}: holds no array {missing[0]!r} ({len(missing)} of "
                                  f"{len(keys)} missing)")
            return [z[k] for k in keys]
    except ExportError:
        raise
    except Exception as e:  # noqa: BLE001  (zip / npy errors of a corrupt file)
        raise ExportError(f"{file}: not a readable weights file ({type(e).__name__}: "
                          f"{str(e)[:200]})") from None


def _match_weights(file: pathlib.Path, exp: Any, weights: list[np.ndarray]) -> list[np.ndarray]:
    """``weights`` checked against the program's leading arguments (shape, dtype width) and
    viewed as their dtypes (bfloat16 is stored as uint16)."""
    avals = exp.in_avals
    if len(avals) < len(weights):
        raise ExportError(f"{file}: takes {len(avals)} arguments, fewer than the {len(weights)} weights")
    out = []
    for i, (w, aval) in enumerate(zip(weights, avals)):
        if tuple(w.shape) != tuple(aval.shape) or w.dtype.itemsize != aval.dtype.itemsize:
            raise ExportError(f"{file}: weight {i} is {w.dtype}{list(w.shape)} in the weights file, "
                              f"the program takes {aval.dtype}{list(aval.shape)} (mixed exports?)")
        out.append(w if w.dtype == aval.dtype else w.view(aval.dtype))
    return out


def _cpu_identity() -> list[str]:
    """The processor model and its feature flags (what XLA's CPU code generation targets)."""
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return [platform.machine(), platform.processor()]
    model = flags = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in ("model name", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = " ".join(sorted(value.split()))
    return [platform.machine(), model, flags]


def machine_key() -> str:
    """What a compiled executable is valid for: JAX and jaxlib versions, the backend (platform,
    its version, the device kind) and, on CPU, the processor model and feature flags."""
    import jaxlib  # noqa: PLC0415

    dev = jax.devices()[0]
    parts = [jax.__version__, jaxlib.__version__, dev.client.platform, dev.client.platform_version,
             dev.device_kind]
    if dev.platform == "cpu":
        parts += _cpu_identity()
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _aot_file(root: pathlib.Path, name: str, program_sha: str) -> pathlib.Path:
    key = hashlib.sha256(f"{machine_key()}\n{program_sha}".encode()).hexdigest()[:20]
    return root / AOT_DIR / f"{name}-{key}.xla"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: pathlib.Path) -> str:
    """The sha256 of the file ``path``, read in 16 MiB blocks (weights and ONNX models are
    hundreds of MiB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            h.update(block)
    return h.hexdigest()


def _trusted_executable(root: pathlib.Path, meta: dict, file: pathlib.Path) -> bytes:
    """The bytes of saved executable ``file``, checked against the sha256 that
    ``meta.json["executables"]`` recorded when it was written (:class:`ExportError` naming the
    file, before anything is unpickled, where it is not listed or differs)."""
    rel = f"{AOT_DIR}/{file.name}"
    entry = (meta.get("executables") or {}).get(rel)
    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
        raise ExportError(f"{file}: not listed with a sha256 in {root / META_FILE} (an executable "
                          "not written by warmup(save=True) of this export); not loaded: delete "
                          f"{root / AOT_DIR} or load without trust_executables")
    data = file.read_bytes()
    got = _sha256(data)
    if got != entry["sha256"]:
        raise ExportError(f"{file}: sha256 {got[:16]}..., {root / META_FILE} records "
                          f"{entry['sha256'][:16]}... (replaced or corrupt); not loaded")
    return data


def _load_compiled(data: bytes, exp: Any) -> Any:
    """The compiled executable serialized in ``data`` for program ``exp`` (a
    ``jax.stages.Compiled`` taking ``exp``'s arguments positionally). Unpickles ``data``: only
    for bytes checked by :func:`_trusted_executable` (or just written by this process)."""
    from jax.experimental import serialize_executable  # noqa: PLC0415

    if b"lapack" in bytes(exp.mlir_module_serialized):   # LAPACK calls: register their handlers
        from jax._src.lax import linalg  # noqa: PLC0415  (what exp.call does before lowering)
        linalg.initialize_lapack()
    n = len(exp.in_avals)
    in_tree = jax.tree_util.tree_structure((tuple(range(n)), {}))
    out_tree = jax.tree_util.tree_structure(tuple(range(len(exp.out_avals))))
    return serialize_executable.deserialize_and_load(data, in_tree, out_tree)


def _use_compile_cache(root: pathlib.Path, cache: str | bool) -> None:
    """Point JAX's persistent compilation cache (a process-wide setting) at ``root/xla_cache``
    (or the folder ``cache``) unless ``cache`` is False or the process configured one already."""
    if cache is False or jax.config.jax_compilation_cache_dir:
        return
    folder = root / "xla_cache" if cache is True else pathlib.Path(cache)
    try:
        folder.mkdir(exist_ok=True)
    except OSError:
        return                  # a read-only export folder: compile on every start
    jax.config.update("jax_compilation_cache_dir", str(folder))


@dataclasses.dataclass(frozen=True)
class SkippedFrame:
    """What :meth:`Segmenter.segment_stream` yields, with ``on_bad_frame="skip"``, in place of
    a frame it could not segment (bad points, or larger than the largest bucket): its name and
    why."""

    name: str
    reason: str


ON_BAD_FRAME = ("raise", "skip")


class Segmenter:
    """An exported SFPNet, ready to segment frames (see the module doc)."""

    def __init__(self, root: pathlib.Path, meta: dict, programs: dict[str, Any],
                 calls: dict[str, Any] | None = None, backend: str = "jax",
                 weights: Sequence[Any] = ()):
        self.root = root
        self.meta = meta
        self.layout = Layout.from_json(meta["layout"])
        self.buckets = [Bucket.from_json(b) for b in meta["buckets"]]
        self.class_names: tuple[str, ...] = tuple(meta["class_names"])
        self.voxel_size = float(meta["voxel_size"])
        self.point_range = tuple(meta["point_range"]) if meta["point_range"] else None
        self.input_channels = int(meta["input_channels"])
        self.tables = str(meta.get("tables", "host"))
        """``host``: this process builds the neighbour tables (NumPy); ``device``: the program
        does, from padded voxels; ``points``: the program voxelizes the padded points too (the
        export's ``--tables``)."""
        self.backend = backend
        self._exported = programs
        self._weights = tuple(weights)          # on the device once, leading arguments of every call
        self._calls = calls if calls is not None else {name: jax.jit(exp.call) for name, exp in programs.items()}
        self._program_sha: dict[str, str] = {}
        self._aot_files: dict[str, tuple[pathlib.Path, bytes]] = {}   # checked, not yet submitted
        self._pending: dict[str, tuple[pathlib.Path, concurrent.futures.Future]] = {}
        self._loader: concurrent.futures.ThreadPoolExecutor | None = None
        self.load_seconds = 0.0
        self.compiled_from: dict[str, str] = {}
        """Per bucket, once its first call is resolved: ``"aot"`` (the saved executable),
        ``"jit"`` (the program, compiled or fetched from the compile cache)."""

    @classmethod
    def load(cls, path: str | pathlib.Path, *, backend: str = "jax",
             threads: int = 1, compile_cache: str | bool = False,
             trust_executables: bool = False,
             allow_inexact_threads: bool = False) -> "Segmenter":
        """Read ``meta.json`` and deserialize every bucket's program (:class:`ExportError`
        naming the file when anything is missing, truncated or of another version).

        ``backend="onnxruntime"`` runs the ``bucket_<i>.onnx`` models instead (exported with
        ``--format=jax,onnx``) on onnxruntime's CPU provider with ``threads`` intra-op threads:
        1 only, unless ``allow_inexact_threads`` (measured with onnxruntime 1.32 on the default
        model: with 2 threads the logits change from run to run, 3e-7 to 1.8e-2 relative off
        the jax program over 6 runs; 1 thread: 2.7e-7 every run; docs/deploy.md).

        ``compile_cache``: XLA compiles each bucket's program on its first call (tens of seconds
        for the paper configuration). ``False`` (default): the process's own JAX settings are
        left alone (a cache the process configured is used as usual). ``True``: where the
        process has configured no cache, point JAX's persistent compilation cache at
        ``DIR/xla_cache`` (filled by the export's ``--precompile``), so later starts skip the
        compile; a path: that folder. This sets the **process-wide**
        ``jax_compilation_cache_dir``: every later compile of the process (the host
        application's own too) lands there, so it is opt-in. :meth:`warmup` compiles every
        bucket ahead of the first frame.

        ``trust_executables``: by default nothing in the folder is executed or unpickled (the
        programs are ``jax.export`` serializations, the weights are read with
        ``np.load(allow_pickle=False)``) and ``DIR/aot`` is ignored. With ``True``, where
        ``DIR/aot`` holds a bucket's executable compiled for this kind of machine
        (:meth:`warmup` with ``save=True``, run by the export's ``--precompile``), its sha256 is
        checked against ``meta.json["executables"]`` (:class:`ExportError` on a mismatch or an
        unlisted file, before it is read further) and a background thread loads it while
        ``load`` reads the weights and during the first frame's host work: no lowering, no
        cache lookup (the start-up cost of the program path). Loading one unpickles it, which
        can run arbitrary code: trust only folders you made or got from someone you trust. One
        that does not load falls back to the program with a warning."""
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
        backend = process_platform()          # "cuda" on NVIDIA, where default_backend() says "gpu"
        programs, shas, files = {}, {}, {}
        for entry in meta["buckets"]:
            file = root / str(entry.get("file", ""))
            if not file.is_file():
                raise ExportError(f"{file}: missing (listed in {root / META_FILE})")
            data = file.read_bytes()
            if "bytes" in entry and len(data) != int(entry["bytes"]):
                raise ExportError(f"{file}: {len(data)} bytes, {root / META_FILE} says "
                                  f"{entry['bytes']} (truncated or replaced)")
            sha = _sha256(data)
            if "sha256" in entry and sha != entry["sha256"]:
                raise ExportError(f"{file}: sha256 {sha[:16]}..., {root / META_FILE} records "
                                  f"{entry['sha256'][:16]}... (corrupt or replaced)")
            try:
                exp = jax.export.deserialize(bytearray(data))
            except Exception as e:  # noqa: BLE001  (flatbuffer / MLIR errors of a corrupt file)
                raise ExportError(f"{file}: not a readable jax.export program "
                                  f"({type(e).__name__}: {str(e)[:200]})") from None
            check_platform(file, exp.platforms, backend)
            programs[str(entry["name"])] = exp
            shas[str(entry["name"])] = sha
            files[str(entry["name"])] = file
        if not programs:
            raise ExportError(f"{root / META_FILE}: lists no buckets")
        seg = cls(root, meta, programs)
        seg._program_sha = shas
        # the saved executable loads on its thread while the weights are read and copied
        if trust_executables:
            seg._start_aot_loads()
        try:
            weights = _read_weights(root, meta)
            for name, exp in programs.items():         # every program takes the same weights
                typed = _match_weights(files[name], exp, weights)
        except BaseException:
            seg.close()
            raise
        seg._weights = tuple(jax.device_put(typed)) if weights else ()
        seg.load_seconds = time.perf_counter() - t0
        return seg

    def close(self) -> None:
        """Stop loading saved executables that no frame asked for yet (the thread finishes the
        one it is reading)."""
        if self._loader is not None:
            self._loader.shutdown(wait=False, cancel_futures=True)

    def _start_aot_loads(self) -> None:
        """Load the saved executable of the smallest bucket (that of most frames) on a
        background thread now, the other buckets' after the first frame (:meth:`_finish`: a
        load would otherwise compete with that frame's run for the cores) or when a frame
        needs one; :meth:`_call` waits for the one it needs. Every file is checked against its
        recorded sha256 first (:func:`_trusted_executable`), before any is unpickled."""
        for b in sorted(self.buckets, key=lambda b: b.voxels[0]):
            file = _aot_file(self.root, b.name, self._program_sha[b.name])
            if file.is_file():
                self._aot_files[b.name] = (file, _trusted_executable(self.root, self.meta, file))
        if self._aot_files:
            self._loader = concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                 thread_name_prefix="sfpnet-aot")
            self._submit_aot(next(iter(self._aot_files)))

    def _submit_aot(self, name: str) -> None:
        file, data = self._aot_files.pop(name)
        self._pending[name] = (file, self._loader.submit(_load_compiled, data, self._exported[name]))

    def _submit_remaining_aot(self) -> None:
        for name in list(self._aot_files):
            self._submit_aot(name)

    def _call(self, name: str):
        """The callable of bucket ``name``: its saved executable where one loaded, else the
        jitted program."""
        if name in self._aot_files:
            self._submit_aot(name)
        if name in self._pending:
            file, future = self._pending.pop(name)
            try:
                self._calls[name] = future.result()
                self.compiled_from[name] = "aot"
            except Exception as e:  # noqa: BLE001  (XLA's errors of a stale or corrupt executable)
                warnings.warn(f"{file}: compiled executable not loadable ({type(e).__name__}: "
                              f"{str(e)[:200]}); compiling bucket {name} from its program instead",
                              stacklevel=3)
        self.compiled_from.setdefault(name, "jit")
        return self._calls[name]

    def warmup(self, save: bool = False) -> float:
        """Compile every bucket's program now (filling the compile cache); seconds taken.

        ``save``: also write each compiled executable to ``DIR/aot/<bucket>-<key>.xla`` (the
        key: this machine kind, JAX version and the program, :func:`machine_key`), which later
        loads on the same kind of machine use instead of lowering the program. Each file is
        read back once to check it (an executable that JAX fetched from its compile cache does
        not serialize completely, measured with JAX 0.10.2: such a bucket gets no file and a
        warning; the export clears the cache before precompiling for that reason). The sha256 of
        every file written is recorded in ``meta.json["executables"]`` (what
        ``load(trust_executables=True)`` checks)."""
        from jax.experimental import serialize_executable  # noqa: PLC0415

        t0 = time.perf_counter()
        saved: dict[str, dict] = {}
        for name, exp in self._exported.items():
            compiled = jax.jit(exp.call).lower(*exp.in_avals).compile()
            if not save:
                continue
            file = _aot_file(self.root, name, self._program_sha[name])
            file.parent.mkdir(exist_ok=True)
            blob = serialize_executable.serialize(compiled)[0]
            tmp = file.with_suffix(".tmp")
            tmp.write_bytes(blob)
            try:
                _load_compiled(blob, exp)
            except Exception as e:  # noqa: BLE001
                tmp.unlink()
                warnings.warn(f"bucket {name}: its compiled executable does not load back "
                              f"({type(e).__name__}: {str(e)[:200]}); no {file.name} written",
                              stacklevel=2)
                continue
            tmp.replace(file)
            saved[f"{AOT_DIR}/{file.name}"] = {"bucket": name, "sha256": _sha256(blob),
                                               "bytes": len(blob)}
        if saved:
            self._record_executables(saved)
        return time.perf_counter() - t0

    def _record_executables(self, saved: dict[str, dict]) -> None:
        """Add ``saved`` (``aot/<file>`` -> bucket, sha256, bytes) to ``meta.json["executables"]``
        (entries whose file is gone are dropped), written to a temporary file and renamed."""
        path = self.root / META_FILE
        meta = _read_meta(self.root)
        old = meta.get("executables") if isinstance(meta.get("executables"), dict) else {}
        meta["executables"] = {**{k: v for k, v in old.items() if (self.root / k).is_file()}, **saved}
        tmp = path.with_name(f".{META_FILE}.tmp")
        tmp.write_text(json.dumps(meta, indent=1))
        tmp.replace(path)
        self.meta = meta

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
            # the graph, and its external data (the weights) where the export wrote them apart
            # (bucket_<i>.onnx.data; older exports: one file): onnxruntime reads that file
            # from beside the graph
            checked = [(file, entry.get("onnx_sha256"))]
            if entry.get("onnx_data_file"):
                data = root / entry["onnx_data_file"]
                if not data.is_file():
                    raise ExportError(f"{data}: missing (the external data of {file.name}, listed in "
                                      f"{root / META_FILE})")
                checked.append((data, entry["onnx_data_sha256"]))
            for f, want in checked:
                if want is None:
                    continue
                sha = file_sha256(f)
                if sha != want:
                    raise ExportError(f"{f}: sha256 {sha[:16]}..., {root / META_FILE} records "
                                      f"{str(want)[:16]}... (corrupt or replaced)")
            try:
                sess = ort.InferenceSession(str(file), sess_options=opts, providers=["CPUExecutionProvider"])
            except Exception as e:  # noqa: BLE001  (onnxruntime's errors of a corrupt file)
                raise ExportError(f"{file}: not a loadable ONNX model ({str(e)[:200]})") from None
            names = [i.name for i in sess.get_inputs()]
            calls[str(entry["name"])] = (lambda s, n: lambda *xs: tuple(s.run(None, dict(zip(n, xs)))))(sess, names)
        return cls(root, meta, {}, calls=calls, backend="onnxruntime")

    # ------------------------------------------------------------------------------------------

    def prepare(self, points: np.ndarray, name: str = "frame"
                ) -> tuple[Prepared | PreparedVoxels | PreparedPoints, Bucket, list[np.ndarray]]:
        """Host work of one frame: check it, voxelize (not for exports from points), tables
        (host-table exports only), the bucket and its padded inputs. With device tables the
        bucket is the smallest that holds the frame's voxels (when known here) and points; the
        program reports the rest (:meth:`_finish`)."""
        if self.tables == "points":
            prep = prepare_raw(points, self.layout, where=name)
            bucket = self._device_buckets(prep)[0]
            return prep, bucket, pack_points(prep, bucket)
        if self.tables == "device":
            prep = prepare_points(points, self.layout, voxel_size=self.voxel_size,
                                  point_range=self.point_range, where=name)
            bucket = self._device_buckets(prep)[0]
            return prep, bucket, pack_voxels(prep, bucket)
        prep = prepare(points, self.layout, voxel_size=self.voxel_size,
                       point_range=self.point_range, where=name)
        bucket = choose_bucket(prep, self.buckets, self.layout)
        return prep, bucket, pack(prep, bucket, self.layout)

    def _device_buckets(self, prep: PreparedVoxels | PreparedPoints) -> list[Bucket]:
        """The buckets, smallest first, that hold ``prep``'s level-0 voxels (when voxelized
        here) and points."""
        voxels = getattr(prep, "num_voxels", 0)
        fits = [b for b in sorted(self.buckets, key=lambda b: b.voxels[0])
                if b.voxels[0] >= voxels and b.points >= prep.num_points]
        if not fits:
            largest = max(self.buckets, key=lambda b: b.voxels[0])
            what = f" / {voxels} voxels" if isinstance(prep, PreparedVoxels) else ""
            raise BucketError(f"{prep.name}: frame of {prep.num_points} points{what} "
                              f"does not fit the largest exported bucket {largest.name!r} (it holds "
                              f"{largest.voxels[0]} voxels, {largest.points} points); re-export with "
                              "larger --capacities (frames are never truncated)")
        return fits

    def _prepare_on_device(self, points: np.ndarray, name: str):
        """:meth:`prepare`, with the inputs already copied to the device (the stream's host
        thread does it while the previous frame runs)."""
        prep, bucket, inputs = self.prepare(points, name)
        if self.backend == "jax":
            inputs = jax.device_put(inputs)
        return prep, bucket, inputs

    def run(self, bucket: Bucket, inputs: Sequence[np.ndarray]) -> tuple[jax.Array, ...]:
        """Dispatch the program of ``bucket`` (asynchronously): ``(voxel logits, point labels)``,
        and ``needs`` with device tables, and ``point_voxel`` from points."""
        return self._call(bucket.name)(*self._weights, *inputs)

    def _finish(self, prep, outputs, return_probs: bool, bucket: Bucket | None = None):
        if self.tables in DEVICE_TABLES:
            outputs = self._fit_device(prep, bucket, outputs)
        logits, labels = outputs[0], outputs[1]
        labels = np.asarray(labels)[:prep.num_points]
        if self._aot_files:
            self._submit_remaining_aot()
        if not return_probs:
            return labels
        if isinstance(prep, PreparedPoints):
            z = np.asarray(logits)[:int(np.asarray(outputs[2])[0])]
            rows = np.asarray(outputs[3])[:prep.num_points]
        elif isinstance(prep, PreparedVoxels):
            z, rows = np.asarray(logits)[:prep.num_voxels], prep.inverse
        else:
            z, rows = np.asarray(logits)[:prep.voxels[0]], prep.point_voxel
        z = z.astype(np.float32)
        z = np.exp(z - z.max(-1, keepdims=True))
        probs = z / z.sum(-1, keepdims=True)
        return labels, probs[rows]

    def _fit_device(self, prep: PreparedVoxels | PreparedPoints, bucket: Bucket, outputs):
        """The outputs of the first bucket whose capacities held ``prep`` (by the program's
        ``needs``): a frame whose coarser levels or rulebooks overflowed runs again in the next
        larger bucket; :class:`BucketError` if none holds it (never truncated)."""
        tried = []
        candidates = self._device_buckets(prep)
        start = next(i for i, b in enumerate(candidates) if b.name == bucket.name)
        for b in candidates[start:]:
            if b is not bucket:
                pack_of = pack_points if isinstance(prep, PreparedPoints) else pack_voxels
                outputs = self.run(b, pack_of(prep, b))
            why = needs_overflow(np.asarray(outputs[2]), b, self.layout, prep.num_points, prep.name)
            if why is None:
                return outputs
            tried.append(f"{b.name}: {why}")
        raise BucketError(f"{prep.name}: does not fit any exported bucket ({'; '.join(tried)}); "
                          "re-export with larger --capacities (frames are never truncated)")

    def segment(self, points: np.ndarray, *, return_probs: bool = False, name: str = "frame"):
        """``labels [P]`` int32 of ``points [P, input_channels]`` (xyz first); with
        ``return_probs`` also the per-point class probabilities ``[P, K]``."""
        prep, bucket, inputs = self.prepare(points, name)
        return self._finish(prep, self.run(bucket, inputs), return_probs, bucket)

    def segment_stream(self, frames: Iterable, *, return_probs: bool = False,
                       prefetch: int = 1, on_bad_frame: str = "raise") -> Iterator:
        """Segment ``frames`` (arrays, or ``(name, array)`` pairs) in order, preparing the
        next ``prefetch`` frames on a host thread (voxelization, tables, padding and the copy
        to the device) while the current one runs.

        ``on_bad_frame``: a frame that cannot be segmented (points not ``[P, input_channels]``,
        NaN/inf, empty, larger than the largest bucket: a :class:`UserInputError` naming it)
        stops the stream with that error (``"raise"``), or is yielded as a
        :class:`SkippedFrame` in its place and the stream goes on (``"skip"``)."""
        if on_bad_frame not in ON_BAD_FRAME:
            raise UserInputError(f"on_bad_frame={on_bad_frame!r}: expected one of "
                                 f"{', '.join(map(repr, ON_BAD_FRAME))}")
        it = iter(frames)

        def host_work(pts, name):
            try:
                return self._prepare_on_device(pts, name)
            except UserInputError as e:
                if on_bad_frame == "raise":
                    raise
                return SkippedFrame(name, str(e))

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
                pending.append(pool.submit(host_work, pts, name))
                return True

            for _ in range(1 + max(0, int(prefetch))):
                if not submit():
                    break
            while pending:
                prepared = pending.pop(0).result()
                if isinstance(prepared, SkippedFrame):
                    submit()
                    yield prepared
                    continue
                prep, bucket, inputs = prepared
                outputs = self.run(bucket, inputs)
                submit()               # the next frame's host work overlaps this frame's run
                try:
                    result = self._finish(prep, outputs, return_probs, bucket)
                except UserInputError as e:      # device tables: the frame fits no bucket
                    if on_bad_frame == "raise":
                        raise
                    result = SkippedFrame(prep.name, str(e))
                yield result

    def __repr__(self) -> str:
        caps = ", ".join(str(b.voxels[0]) for b in self.buckets)
        return (f"Segmenter({self.root}, {len(self.class_names)} classes, voxel {self.voxel_size} m, "
                f"buckets of {caps} voxels)")
