"""Shared test setup: highest matmul precision, CPU, reference-vector location, folders built
once per session (shared by pytest-xdist's workers)."""

import fcntl
import importlib
import os
import pathlib
import shutil


def _with_fast_compiles(flags: str) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with LLVM's optimisation level 0 for the CPU backend,
    unless a level is already set. The tests' programs are tiny, so their run time hardly
    changes, while their compilation, which dominates a cold run of the suite, is much shorter.
    XLA's HLO passes, buffer assignment (what the memory tests read) and the numerics (no fast
    math either way) do not depend on it."""
    if "xla_backend_optimization_level" in flags:
        return flags
    return f"{flags} --xla_backend_optimization_level=0".strip()


# Before JAX starts its backend; the commands and scripts that tests start inherit it.
os.environ["XLA_FLAGS"] = _with_fast_compiles(os.environ.get("XLA_FLAGS", ""))

import jax  # noqa: E402
import pytest  # noqa: E402

from sfpnet_jax.cli import huge_pages_environment  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

REPO = pathlib.Path(__file__).resolve().parents[1]

# Persistent XLA cache shared by the test processes: a program compiled by one test (or by
# an earlier run) is not compiled again. Results are unaffected.
XLA_CACHE = os.environ.get("SFPNET_JAX_TEST_XLA_CACHE", str(REPO / ".pytest_cache" / "xla"))
jax.config.update("jax_compilation_cache_dir", XLA_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
# ... and the commands and scripts that tests start as subprocesses use the same cache (the
# commands' own default is ~/.cache/sfpnet_jax/xla; plain scripts read JAX's variables).
os.environ["SFPNET_JAX_XLA_CACHE"] = XLA_CACHE
os.environ["JAX_COMPILATION_CACHE_DIR"] = XLA_CACHE
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

# Commands started by tests find the huge-pages tunable already set (as a command sets it for
# itself, sfpnet_jax.cli.use_huge_pages), so they do not restart to set it.
_huge_pages = huge_pages_environment(os.environ)
if _huge_pages is not None:
    os.environ["GLIBC_TUNABLES"] = _huge_pages["GLIBC_TUNABLES"]


def shared_dir(tmp_path_factory, name: str, build) -> pathlib.Path:
    """``<session temp>/name``, built by ``build(path)`` once per test session: under pytest-xdist
    the first worker to ask builds it while holding a file lock and the others wait for it and
    read it (the pattern of pytest-xdist's docs for session fixtures), so an expensive fixture
    (a training run) is paid once, not once per worker. Without xdist it is a plain session folder.
    A build that raised is not reused: the next caller builds it again (and fails the same way)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent                  # the session's folder, above each worker's own
    path = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not (root / f"{name}.done").exists():
                if path.exists():
                    shutil.rmtree(path)
                build(path)
                (root / f"{name}.done").touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return path


# Set by .ci/run once it has installed the optional extras: from then on a test that would be
# skipped for a missing extra fails instead, so CI cannot go green with the authors'-checkpoint
# and ONNX tests never run.
REQUIRE_EXTRAS = os.environ.get("SFPNET_REQUIRE_EXTRAS", "") == "1"


def importorskip_extra(module: str, reason: str):
    """``pytest.importorskip(module, reason=reason)`` for a module of an optional extra; under
    ``SFPNET_REQUIRE_EXTRAS=1`` a module that does not import fails the test instead."""
    if not REQUIRE_EXTRAS:
        return pytest.importorskip(module, reason=reason)
    try:
        return importlib.import_module(module)
    except ImportError as e:
        pytest.fail(f"SFPNET_REQUIRE_EXTRAS=1 but {module} does not import ({e}): {reason}", pytrace=False)


def reference_dir() -> pathlib.Path:
    """Folder of the authors' test vectors: $SFPNET_REFERENCE_DIR, else ../shared/reference."""
    env = os.environ.get("SFPNET_REFERENCE_DIR")
    return pathlib.Path(env) if env else REPO.parent / "shared" / "reference"


@pytest.fixture(scope="session")
def official_small() -> pathlib.Path:
    d = reference_dir() / "official-small"
    if not (d / "meta.json").exists():
        pytest.skip(f"reference vectors not found at {d} (set SFPNET_REFERENCE_DIR)")
    return d


@pytest.fixture(scope="session")
def official_pth(request) -> pathlib.Path:
    """The authors' DataParallel ``.pth`` of the fixture; reading it needs the ``torch`` extra.
    Under ``SFPNET_REQUIRE_EXTRAS=1`` missing reference vectors fail these tests too."""
    if REQUIRE_EXTRAS and not (reference_dir() / "official-small" / "meta.json").exists():
        pytest.fail(f"SFPNET_REQUIRE_EXTRAS=1 but the reference vectors are not at {reference_dir()}", pytrace=False)
    official_small = request.getfixturevalue("official_small")
    importorskip_extra("torch", reason="reading the authors' .pth needs torch (pip install -e '.[torch]')")
    return official_small / "state_dict_dataparallel.pth"


# Modules of long tests (whole training runs, cold compiles of several minutes in all), run
# before the others: pytest-xdist hands out tests in collection order, so at the end of the
# alphabet they were the last thing one worker did while the other had nothing left (the longest
# tests first is what keeps two workers busy to the end). Order within a module is kept.
# test_parity_train's one test (the authors' model's gradient, compiled) and test_model's
# forwards are the longest single tests after those.
RUN_FIRST = ("test_train.py", "test_visualize.py", "test_parity_train.py", "test_model.py")


def pytest_collection_modifyitems(config, items):
    """Tests that read the authors' ``.pth`` carry the ``torch`` marker, so that CI can run
    them on their own once the extra is installed (``-m torch``). The modules of
    :data:`RUN_FIRST` go first."""
    for item in items:
        if "official_pth" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.torch)
    rank = {name: i for i, name in enumerate(RUN_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))       # stable
