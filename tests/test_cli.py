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
from sfpnet_jax.official.state_dict import CheckpointMismatch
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


def _command(*args, timeout=120, **environ):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu", **environ)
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


def test_absl_flag_errors_exit_2(tmp_path):
    """The real command line in a subprocess: an unknown flag, a missing required flag,
    ``--help`` and a bad ``SFPNET_STOP_TIMEOUT_S`` (the other flag errors go through the same wrapper in-process:
    test_config_validated_before_anything_runs)."""
    p = _command("experiments.train", "--bogus=1")
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and p.stderr.startswith("error: Unknown command line flag 'bogus'"), p.stderr
    p = _command("experiments.make_synthetic", "--frames=3")  # a required flag missing
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--out" in p.stderr, p.stderr
    p = _command("experiments.train", "--help")
    assert p.returncode == 0 and "--config" in p.stdout and "--dataset" in p.stdout
    p = _command("experiments.train", f"--workdir={tmp_path / 'never_written'}", SFPNET_STOP_TIMEOUT_S="soon")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert p.stderr == "error: SFPNET_STOP_TIMEOUT_S='soon' is not a number of seconds\n", p.stderr
    assert not (tmp_path / "never_written").exists()


@pytest.mark.parametrize("args,msg", [
    (("--bogus=1",), "error: Unknown command line flag 'bogus'"),
    (("--num_devices=x",), "error: flag --num_devices=x"),
    (("--config.batch_size=x",), "error: flag --config.batch_size=x"),
    (("--config.nope=1",), "error: --config.nope: no such field 'nope'"),
    (("positional",), "error: unexpected arguments ['positional']"),
    (("--config.batch_size=0",), "error: config.batch_size=0: must be >= 1"),
    (("--config.num_epochs=-1",), "error: config.num_epochs=-1: must be >= 0"),
    (("--config.num_train_steps=-5",), "error: config.num_train_steps=-5: must be >= 0"),
    (("--config.optimizer.lr=0",), "error: config.optimizer.lr=0.0: must be > 0"),
    (("--config.optimizer.lr=-1e-3",), "error: config.optimizer.lr=-0.001: must be > 0"),
    (("--config.dataset=nope",), "error: config.dataset='nope': unknown dataset 'nope'"),
])
def test_config_validated_before_anything_runs(args, msg, tmp_path):
    """absl's flag errors and the config's checks, in-process through the commands' wrapper
    (test_absl_flag_errors_exit_2 covers the subprocess path): one error line, exit 2, nothing
    written."""
    import io

    from experiments import train
    from sfpnet_jax.cli import run

    err = io.StringIO()
    rc = run(lambda: train.main([*args, f"--workdir={tmp_path / 'never_written'}"]), stderr=err)
    assert rc == 2, err.getvalue()
    assert err.getvalue().startswith(msg) and len(err.getvalue().strip().splitlines()) == 1, err.getvalue()
    assert not (tmp_path / "never_written").exists()


def test_dataset_without_data_root_shows_the_layout():
    p = _command("experiments.train", "--dataset=pandaset")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert p.stderr.startswith("error: --dataset=pandaset needs --data_root")
    assert "Expected layout:" in p.stderr and "00.pkl.gz" in p.stderr


def test_config_flag_and_dataset_shorthand_agree():
    from experiments import common, train

    fv, config = train.parse_args(["--dataset=pandaset", "--data_root=/x", "--config.optimizer.lr=4e-4"])
    fv2, config2 = train.parse_args([f"--config={common.config_file('pandaset')}", "--data_root=/x",
                                     "--config.optimizer.lr=4e-4"])
    assert config.to_dict() == config2.to_dict()
    assert config.optimizer.lr == 4e-4 and config.dataset == "pandaset" and config.data_root == "/x"
    _, default = train.parse_args([])
    assert default.to_dict() == common.load_config("synthetic").to_dict()


def test_huge_pages_environment():
    from sfpnet_jax.cli import huge_pages_environment as env_for

    glibc, thp = ("glibc", "2.36"), "always [madvise] never\n"
    env = env_for({"PATH": "/bin"}, glibc, thp)
    if not sys.platform.startswith("linux"):
        assert env is None
        return
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    # appended to tunables already set; nothing to do once it is there
    assert env_for({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, glibc, thp)["GLIBC_TUNABLES"] == \
        "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert env_for({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, glibc, thp) is None
    assert env_for({"SFPNET_HUGE_PAGES": "0"}, glibc, thp) is None
    assert env_for({}, ("glibc", "2.31"), thp) is None            # tunable unknown before 2.35
    assert env_for({}, ("", ""), thp) is None                     # musl and other libcs
    assert env_for({}, glibc, "always madvise [never]\n") is None  # transparent huge pages off


def test_program_restarts_once_with_huge_pages(tmp_path):
    """A program calling use_huge_pages() runs again with the tunable set, its arguments intact,
    and only once (the restarted program finds the tunable and goes on)."""
    from sfpnet_jax.cli import huge_pages_environment

    prog = tmp_path / "prog.py"
    prog.write_text("import os, sys\nprint('start', flush=True)\n"
                    "from sfpnet_jax.cli import use_huge_pages\nuse_huge_pages()\n"
                    "print(os.environ.get('GLIBC_TUNABLES'), sys.argv[1:])\n")
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "SFPNET_HUGE_PAGES")}
    env["PYTHONPATH"] = str(REPO)
    out = subprocess.run([sys.executable, str(prog), "--a=1", "b"], env=env, capture_output=True,
                         text=True, check=True).stdout.splitlines()
    if huge_pages_environment(env) is None:
        assert out == ["start", "None ['--a=1', 'b']"]
    else:
        assert out == ["start", "start", "glibc.malloc.hugetlb=1 ['--a=1', 'b']"]
    env["SFPNET_HUGE_PAGES"] = "0"
    out = subprocess.run([sys.executable, str(prog)], env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out == ["start", "None []"]
