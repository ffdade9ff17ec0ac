"""Shared test setup: highest matmul precision, CPU, reference-vector location."""

import os
import pathlib

import jax
import pytest

from sfpnet_jax.cli import huge_pages_environment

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
def official_pth(official_small) -> pathlib.Path:
    """The authors' DataParallel ``.pth`` of the fixture; reading it needs the ``torch`` extra."""
    pytest.importorskip("torch", reason="reading the authors' .pth needs torch (pip install -e '.[torch]')")
    return official_small / "state_dict_dataparallel.pth"


def pytest_collection_modifyitems(config, items):
    """Tests that read the authors' ``.pth`` carry the ``torch`` marker, so that CI can run
    them on their own once the extra is installed (``-m torch``)."""
    for item in items:
        if "official_pth" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.torch)
