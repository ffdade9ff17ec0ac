"""The interleaved-rounds protocol of ``scripts/bench_train.py --official DIR --rounds R``: two warm
child processes take turns and each round's ratio compares their own medians."""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "bench_train.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_train_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def fake_child(times: list[float], steps: int = 2) -> list[str]:
    """A child speaking the protocol through the script's ``serve_rounds`` (from
    ``scripts/harness/rounds.py``): round r's steps take ``times[r]`` seconds each (reported,
    not slept)."""
    code = f"""
import importlib.util, json, sys
spec = importlib.util.spec_from_file_location("b", {str(SCRIPT)!r})
b = importlib.util.module_from_spec(spec); spec.loader.exec_module(b)
times = {times!r}
calls = []
def run_steps(n):
    calls.append(n)
    return [times[len(calls) - 1]] * n
rounds = b.serve_rounds(run_steps, {steps})
assert sys.argv[-1] == "--_serve", sys.argv
print("RESULT" + json.dumps({{"rounds": rounds, "step_s_median": times[0]}}), flush=True)
"""
    return [sys.executable, "-c", code]


def test_rounds_alternate_and_ratios_are_per_round(bench):
    ours, theirs, ratios = bench.interleaved_rounds(fake_child([1.0, 3.0, 2.0]),
                                                    fake_child([2.0, 4.0, 8.0]), rounds=3)
    assert ratios == [0.5, 0.75, 0.25]
    assert ours["rounds"] == [[1.0, 1.0], [3.0, 3.0], [2.0, 2.0]]
    assert theirs["rounds"] == [[2.0, 2.0], [4.0, 4.0], [8.0, 8.0]]


def test_a_child_that_dies_is_reported_with_its_stderr(bench):
    dying = [sys.executable, "-c", "import sys; sys.stderr.write('no spconv here\\n'); sys.exit(3)"]
    with pytest.raises(RuntimeError, match=r"authors' benchmark child exited \(code 3\) before "
                                           r"'READY':\nno spconv here"):
        bench.interleaved_rounds(fake_child([1.0]), dying, rounds=1)


def test_rounds_need_the_paper_config(bench, capsys):
    with pytest.raises(SystemExit):
        bench.main(["--configs", "default", "--official", "/nowhere", "--rounds", "2"])
    assert "add paper to --configs" in capsys.readouterr().err


def test_plot_from_redraws_the_saved_default_run(bench, tmp_path):
    png = tmp_path / "curve.png"
    saved = SCRIPT.parents[1] / "docs" / "default_run.json"
    assert bench.main(["--plot-from", str(saved), "--default-run-plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_from_a_json_without_a_default_run_names_the_file(bench, tmp_path):
    from sfpnet_jax.errors import UserInputError

    saved = tmp_path / "steps_only.json"
    saved.write_text('{"steps": []}')
    with pytest.raises(UserInputError, match=r"steps_only.json: no 'default_run' result"):
        bench.main(["--plot-from", str(saved), "--default-run-plot", str(tmp_path / "x.png")])


def test_paper_lidar_flag_builds_the_spinning_spec(bench):
    """``--paper_lidar BEAMSxAZIMUTH`` (bench_train, bench_infer): the simulator's spinning LiDAR
    with those beams and azimuth steps, the rest of its spec unchanged; malformed values exit."""
    from harness.frames import lidar_of
    from sfpnet_jax.data.simulator import LIDARS

    spec = lidar_of("64x1900")
    assert (spec.n_beams, spec.n_azimuth, spec.num_rays) == (64, 1900, 64 * 1900)
    base = LIDARS["spinning"]
    assert (spec.kind, spec.elev_deg, spec.max_range) == (base.kind, base.elev_deg, base.max_range)
    assert lidar_of(None) is None and lidar_of("") is None
    for bad in ("64", "64x", "x1900", "0x1900", "sixtyfour"):
        with pytest.raises(SystemExit, match="--paper_lidar"):
            lidar_of(bad)
