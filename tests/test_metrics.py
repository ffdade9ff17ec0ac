"""Tests for sfpnet_jax.train.metrics and sfpnet_jax.train.log_utils."""

from __future__ import annotations

import io
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfpnet_jax.train.jsonsafe import jsonable
from sfpnet_jax.train.log_utils import (
    ProgressBar,
    create_default_writer,
    format_eta,
    format_progress_line,
    read_jsonl,
    summary,
)
from sfpnet_jax.train.metrics import (
    confusion_matrix,
    confusion_matrix_np,
    format_table,
    metrics_to_json,
    segmentation_metrics,
)

IGNORE = 255

# Hand-made example, rows = GT, cols = prediction:
#          pred0 pred1 pred2
#   gt0      3     1     0     (gt total 4)
#   gt1      1     2     1     (gt total 4)
#   gt2      0     0     2     (gt total 2)
#   pred totals 4, 3, 3
# IoU0 = 3 / (4 + 4 - 3) = 3/5, IoU1 = 2 / (4 + 3 - 2) = 2/5,
# IoU2 = 2 / (2 + 3 - 2) = 2/3, mIoU = (3/5 + 2/5 + 2/3) / 3 = 5/9.
# acc = 3/4, 2/4, 2/2 -> mAcc = 3/4; OA = 7/10.
HAND_CONF = np.array([[3, 1, 0], [1, 2, 1], [0, 0, 2]])
HAND_PAIRS = [  # (gt, pred)
    (0, 0), (0, 0), (0, 0), (0, 1),
    (1, 0), (1, 1), (1, 1), (1, 2),
    (2, 2), (2, 2),
]


def _hand_arrays() -> tuple[np.ndarray, np.ndarray]:
    gt = np.array([g for g, _ in HAND_PAIRS] + [IGNORE, IGNORE], np.int32)
    pred = np.array([p for _, p in HAND_PAIRS] + [1, 2], np.int32)
    return pred, gt


def test_hand_computed_confusion_and_metrics() -> None:
    pred, gt = _hand_arrays()
    conf = confusion_matrix_np(pred, gt, 3, IGNORE)
    np.testing.assert_array_equal(conf, HAND_CONF)
    m = segmentation_metrics(conf)
    np.testing.assert_allclose(m["iou"], [3 / 5, 2 / 5, 2 / 3])
    np.testing.assert_allclose(m["miou"], 5 / 9)
    np.testing.assert_allclose(m["acc"], [3 / 4, 1 / 2, 1.0])
    np.testing.assert_allclose(m["macc"], 3 / 4)
    np.testing.assert_allclose(m["oa"], 7 / 10)
    np.testing.assert_array_equal(m["support"], [4, 4, 2])
    assert m["num_points"] == 10


def test_jnp_matches_hand_and_numpy() -> None:
    pred, gt = _hand_arrays()
    conf = jax.jit(confusion_matrix, static_argnums=(2, 3))(pred, gt, 3, IGNORE)
    assert conf.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(conf), HAND_CONF)

    rng = np.random.default_rng(0)
    k, n = 6, 5000
    gt = rng.integers(0, k, n)
    gt[rng.random(n) < 0.1] = IGNORE
    pred = rng.integers(0, k, n)
    valid = rng.random(n) < 0.9
    ref = confusion_matrix_np(pred, gt, k, IGNORE, valid=valid)
    got = confusion_matrix(jnp.asarray(pred), jnp.asarray(gt), k, IGNORE, valid=jnp.asarray(valid))
    np.testing.assert_array_equal(np.asarray(got), ref)
    assert ref.sum() == ((gt != IGNORE) & valid).sum()


def test_ignore_label_and_valid_excluded() -> None:
    pred = np.array([0, 1, 1, 0])
    gt = np.array([0, IGNORE, 1, 1])
    valid = np.array([True, True, True, False])
    expected = np.array([[1, 0], [0, 1]])
    np.testing.assert_array_equal(confusion_matrix_np(pred, gt, 2, IGNORE, valid), expected)
    np.testing.assert_array_equal(np.asarray(confusion_matrix(pred, gt, 2, IGNORE, valid)), expected)
    # ignore label inside the class range (e.g. SemanticKITTI "unlabeled" = 0)
    np.testing.assert_array_equal(
        confusion_matrix_np(np.array([1, 2, 0]), np.array([0, 2, 1]), 3, 0),
        [[0, 0, 0], [1, 0, 0], [0, 0, 1]],
    )


def test_out_of_range() -> None:
    with pytest.raises(ValueError):
        confusion_matrix_np(np.array([0]), np.array([7]), 3, IGNORE)
    with pytest.raises(ValueError):
        confusion_matrix_np(np.array([5]), np.array([0]), 3, IGNORE)
    # jnp version drops them silently
    assert int(confusion_matrix(jnp.array([0, 5]), jnp.array([7, 0]), 3, IGNORE).sum()) == 0


def test_absent_class_is_nan_and_excluded() -> None:
    conf = np.zeros((4, 4), np.int64)
    conf[:3, :3] = HAND_CONF
    m = segmentation_metrics(conf)
    assert math.isnan(m["iou"][3]) and math.isnan(m["acc"][3])
    np.testing.assert_allclose(m["miou"], 5 / 9)
    np.testing.assert_allclose(m["macc"], 3 / 4)
    # Class 3 only predicted (one gt-2 point predicted as 3): IoU3 = 0 and counts.
    conf[2, 3] = 1
    m = segmentation_metrics(conf)
    assert m["iou"][3] == 0.0 and math.isnan(m["acc"][3])
    np.testing.assert_allclose(m["iou"][2], 2 / 4)  # 2 / (3 + 3 - 2)
    np.testing.assert_allclose(m["miou"], (3 / 5 + 2 / 5 + 2 / 4 + 0) / 4)
    empty = segmentation_metrics(np.zeros((2, 2)))
    assert math.isnan(empty["miou"]) and math.isnan(empty["oa"])


def test_format_table_and_json(tmp_path) -> None:
    conf = np.zeros((4, 4), np.int64)
    conf[:3, :3] = HAND_CONF
    m = segmentation_metrics(conf)
    names = ["car", "bicycle", "motorcycle", "truck"]
    table = format_table(m, names, "SemanticKITTI val", abbrev=5)
    lines = table.splitlines()
    assert lines[0] == "SemanticKITTI val"
    header = [c.strip() for c in lines[2].split("|")]
    row = [c.strip() for c in lines[4].split("|")]
    assert header == ["mIoU", "car", "bicyc", "motor", "truck"]
    assert row == ["55.6", "60.0", "40.0", "66.7", "-"]
    assert lines[-1] == "mAcc 75.0   OA 70.0"

    out = metrics_to_json(m, names, tmp_path / "m.json")
    loaded = json.loads((tmp_path / "m.json").read_text())
    assert loaded == out
    assert loaded["iou"]["truck"] is None
    assert loaded["iou"]["bicycle"] == pytest.approx(0.4)
    assert loaded["miou"] == pytest.approx(5 / 9)
    assert loaded["support"] == {"car": 4, "bicycle": 4, "motorcycle": 2, "truck": 0}


# ----------------------------------------------------------------------------
# log_utils (metric writers / ProgressBar / summary), jsonsafe
# ----------------------------------------------------------------------------


def test_metric_writer_jsonl_and_tensorboard(tmp_path) -> None:
    logdir = tmp_path / "logs"
    with create_default_writer(logdir) as w:
        w.write_scalars(1, {"loss": 2.5, "lr": np.float32(8e-4)})
        w.write_scalars(2, {"loss": jnp.float32(1.5), "miou": float("nan")})
    recs = read_jsonl(logdir / "metrics.jsonl")
    assert [r["step"] for r in recs] == [1, 2]
    assert recs[0]["loss"] == 2.5 and recs[0]["lr"] == pytest.approx(8e-4)
    assert recs[1]["miou"] is None
    assert all(isinstance(r["time"], float) for r in recs)
    events = [f for f in os.listdir(logdir) if f.startswith("events.out.tfevents")]
    assert events and all(os.path.getsize(logdir / f) > 0 for f in events)

    # Resume from step 1: records after step 1 are dropped, new ones appended.
    with open(logdir / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "loss"')  # torn line from a crash
    with create_default_writer(logdir, tensorboard=False, resume_step=1) as w:
        w.write_scalars(2, {"loss": 1.0})
    recs = read_jsonl(logdir / "metrics.jsonl")
    assert [(r["step"], r["loss"]) for r in recs] == [(1, 2.5), (2, 1.0)]


def test_metric_writer_rejects_non_scalars_and_reserved_names(tmp_path) -> None:
    with create_default_writer(tmp_path, tensorboard=False) as w:
        with pytest.raises(ValueError, match="not a scalar"):
            w.write_scalars(0, {"x": np.ones(3)})
        with pytest.raises(ValueError, match="reserved"):
            w.write_scalars(0, {"time": 1.0})


def test_metric_writer_appends_after_a_torn_line_without_resume_step(tmp_path) -> None:
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "lo')
    with create_default_writer(tmp_path, tensorboard=False) as w:
        w.write_scalars(3, {"loss": 1.0})
    assert [(r["step"], r["loss"]) for r in read_jsonl(tmp_path / "metrics.jsonl")] == [(1, 2.0), (3, 1.0)]


def test_just_logging_writer_logs_and_writes_no_file(tmp_path, caplog) -> None:
    """Processes other than 0: the records go to the log, nothing to the workdir."""
    logdir = tmp_path / "w"
    with caplog.at_level("INFO", logger="sfpnet_jax.train.log_utils"):
        with create_default_writer(logdir, just_logging=True) as w:
            w.write_scalars(7, {"train/loss": np.float32(0.25)})
    assert not logdir.exists()
    assert "[7] train/loss=0.25" in caplog.text


def test_jsonable_strict_json() -> None:
    import ml_collections

    cfg = ml_collections.ConfigDict({"a": (1, 2), "b": {"c": np.float32(0.5)}})
    x = {"cfg": cfg, 3: np.arange(3), "nan": float("nan"), "inf": np.float64(np.inf),
         "j": jnp.float32(1.5), "jarr": jnp.array([[1.0, jnp.nan]]), "flag": np.bool_(True),
         "i": np.int64(7), "s": "x", "none": None, "t": True}
    out = jsonable(x)
    assert out == {"cfg": {"a": [1, 2], "b": {"c": 0.5}}, "3": [0, 1, 2], "nan": None, "inf": None,
                   "j": 1.5, "jarr": [[1.0, None]], "flag": True, "i": 7, "s": "x", "none": None, "t": True}
    assert type(out["i"]) is int and type(out["flag"]) is bool and type(out["3"][0]) is int
    json.dumps(out, allow_nan=False)


def test_format_eta() -> None:
    assert format_eta(0) == "0:00:00"
    assert format_eta(59.4) == "0:00:59"
    assert format_eta(3723) == "1:02:03"
    assert format_eta(90061) == "1d 01:01:01"
    assert format_eta(float("nan")) == "?"
    assert format_eta(float("inf")) == "?"


def test_progress_line_format() -> None:
    line = format_progress_line(
        step=250, total=1000, elapsed=50.0, steps_done=250, loss=0.12345,
        lr=8e-4, frames_per_s=12.0,
    )
    assert line == (
        "[ 250/1000  25.0%] loss 0.1235 | lr 8.00e-04 | 12.0 frames/s | "
        "elapsed 0:00:50 | ETA 0:02:30"
    )


def test_progress_bar_non_tty_prints_every_k() -> None:
    t = [0.0]
    buf = io.StringIO()
    bar = ProgressBar(10, print_every=4, stream=buf, is_tty=False, clock=lambda: t[0])
    for step in range(1, 11):
        t[0] += 2.0
        bar.update(step, loss=1.0 / step, lr=1e-3, frames=4)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert [ln.split("]")[0] for ln in lines] == ["[ 4/10  40.0%", "[ 8/10  80.0%", "[10/10 100.0%"]
    # 2 s/step and 4 frames/step: at step 8, 2 steps remain -> ETA 4 s, 2 frames/s.
    assert "ETA 0:00:04" in lines[1] and "2.0 frames/s" in lines[1]
    assert "ETA 0:00:00" in lines[2]


def test_progress_bar_tty_uses_carriage_return() -> None:
    t = [0.0]
    buf = io.StringIO()
    bar = ProgressBar(3, print_every=100, stream=buf, is_tty=True, clock=lambda: t[0])
    for step in range(1, 4):
        t[0] += 1.0
        bar.update(step, loss=0.5)
    bar.close()
    out = buf.getvalue()  # a tqdm bar, rewritten in place, ended by close()
    assert "\r" in out and "3/3" in out and "loss=0.5" in out and out.endswith("\n")


def test_progress_bar_resume_start_step() -> None:
    t = [0.0]
    buf = io.StringIO()
    bar = ProgressBar(100, start_step=90, print_every=5, stream=buf, is_tty=False,
                      clock=lambda: t[0])
    t[0] = 5.0
    bar.update(95)  # 5 steps in 5 s -> 5 left -> ETA 5 s
    assert "ETA 0:00:05" in buf.getvalue()


def test_summary() -> None:
    buf = io.StringIO()
    text = summary({"steps": 1000, "best mIoU": 0.6789, "wall time": "1:00:00"},
                   title="Done", stream=buf)
    assert buf.getvalue() == text + "\n"
    assert text.splitlines()[0] == "Done"
    assert "best mIoU : 0.6789" in text and "steps     : 1000" in text


@pytest.mark.torch
def test_tensorboard_writer_leaves_torch_unimported(tmp_path) -> None:
    """tensorboardX imports torch whenever it is installed (3.6 s and ~240 MB in every training
    run); the writer hides it from that import, and torch still imports afterwards."""
    import subprocess
    import sys

    from tests.conftest import REPO, importorskip_extra

    importorskip_extra("torch", "the check means something only where torch is installed")
    script = f"""
import sys
from sfpnet_jax.train.log_utils import create_default_writer
with create_default_writer({str(tmp_path)!r}) as w:
    w.write_scalars(1, {{"loss": 2.5}})
print("torch imported:", "torch" in sys.modules)
import torch
print("torch afterwards:", torch.zeros(2).sum().item())
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.splitlines() == ["torch imported: False", "torch afterwards: 0.0"], done.stdout
    assert [f for f in os.listdir(tmp_path) if f.startswith("events.out.tfevents")]
