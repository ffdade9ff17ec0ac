"""Commands print user-input errors as `error: <message>` with exit code 2, no traceback."""

import ast
import io
import os
import pathlib
import subprocess
import sys

import pytest

from sfpnet_jax.cli import USAGE_EXIT_CODE, run
from sfpnet_jax.data import DatasetError
from sfpnet_jax.errors import UserInputError
from sfpnet_jax.model.official import CheckpointMismatch
from sfpnet_jax.sparse.batch import CapacityError
from sfpnet_jax.sparse.voxelize import VoxelizationError

REPO = pathlib.Path(__file__).resolve().parent.parent


def _raiser(exc):
    def main():
        raise exc
    return main


@pytest.mark.parametrize("cls", [DatasetError, VoxelizationError, CheckpointMismatch, CapacityError])
def test_user_errors_share_the_base(cls):
    assert issubclass(cls, UserInputError) and issubclass(cls, ValueError)
    err = io.StringIO()
    assert run(_raiser(cls("bad thing in /x/y.bin\nExpected layout:\n  ROOT/")), stderr=err) == 2
    assert err.getvalue() == "error: bad thing in /x/y.bin\nExpected layout:\n  ROOT/\n"


def test_string_system_exit_becomes_code_2():
    err = io.StringIO()
    assert run(_raiser(SystemExit("error: --config.x: no such field")), stderr=err) == USAGE_EXIT_CODE
    assert err.getvalue() == "error: --config.x: no such field\n"
    err = io.StringIO()
    assert run(_raiser(SystemExit("no prefix")), stderr=err) == 2
    assert err.getvalue() == "error: no prefix\n"


def test_other_exits_and_bugs_pass_through():
    assert run(lambda: 0) == 0 and run(lambda: None) == 0 and run(lambda: 3) == 3
    with pytest.raises(SystemExit) as e:
        run(_raiser(SystemExit(2)))
    assert e.value.code == 2
    with pytest.raises(KeyError):  # a bug keeps its traceback
        run(_raiser(KeyError("oops")))
    with pytest.raises(ValueError):  # a plain ValueError is not a user-input error
        run(_raiser(ValueError("internal")))


def _main_blocks():
    files = sorted((REPO / "experiments").glob("*.py")) + sorted((REPO / "scripts").glob("*.py"))
    for path in files:
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
                    and getattr(node.test.left, "id", None) == "__name__"):
                yield path, ast.unparse(node)


def test_every_command_uses_the_wrapper():
    blocks = list(_main_blocks())
    assert len(blocks) >= 10, "expected the experiments/ and scripts/ commands"
    missing = [p.name for p, src in blocks if "run(main)" not in src or "sfpnet_jax.cli" not in src]
    assert not missing, f"commands without sfpnet_jax.cli.run(main): {missing}"


def _command(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_inspect_data_bad_pandaset_layout(tmp_path):
    root = tmp_path / "pandaset"
    (root / "001" / "lidar").mkdir(parents=True)
    (root / "001" / "annotations" / "semseg").mkdir(parents=True)
    p = _command("experiments.inspect_data", "--dataset=pandaset", f"--data_root={root}", "--split=all")
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout
    assert p.stderr.startswith("error: PandaSet: no lidar/NN.pkl.gz or lidar/NN.pkl frames")
    assert "Expected layout:" in p.stderr and "00.pkl.gz" in p.stderr and "or 00.pkl" in p.stderr
    assert str(root) in p.stderr
    # a bad argument the reader rejects
    p = _command("experiments.inspect_data", "--dataset=pandaset", f"--data_root={root}", "--split=test")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert "unknown split 'test'" in p.stderr


def test_train_missing_root_and_bad_dataset(tmp_path):
    p = _command("experiments.train", "--dataset=pandaset", f"--data_root={tmp_path / 'nope'}")
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert "does not exist or is not a folder" in p.stderr and "Expected layout:" in p.stderr
    p = _command("experiments.train", "--dataset=nope")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.startswith("error: no config for --dataset='nope'")
