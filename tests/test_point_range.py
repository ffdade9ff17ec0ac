"""Every point is scored: with a point range, points outside it are clamped (as the authors do),
so evaluation and prediction never fall back to the padding row (which argmax would call
class 0). A point far outside gets the prediction of its clamped voxel, and the confusion matrix
counts every labelled point exactly once."""

import numpy as np
import pytest

from experiments import common
from sfpnet_jax.train import evaluator as evaluate
from sfpnet_jax.data import Frame
from sfpnet_jax.train.state import init_variables

FAR = np.array([1000.0, 0.0, 0.5], np.float32)     # far outside any range
RANGE = (-8.0, -8.0, -3.0, 8.0, 8.0, 2.0)


class WithFarPoints:
    """A dataset view: each frame gets a point far outside the range and one at its clamped
    position (same voxel), both labelled."""

    def __init__(self, base):
        self.base, self.info, self.split = base, base.info, base.split

    def __len__(self):
        return min(2, len(self.base))

    def __getitem__(self, i):
        f = self.base[i]
        clamped = np.clip(FAR, RANGE[:3], RANGE[3:])
        extra = np.zeros((2, f.points.shape[1]), np.float32)
        extra[0, :3], extra[1, :3] = FAR, clamped
        points = np.concatenate([f.points, extra])
        labels = np.concatenate([f.labels, np.array([3, 3], f.labels.dtype)])
        return Frame(points=points, labels=labels, frame_id=f.frame_id, path=f.path)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    c = common.load_config("synthetic")
    c.dataset_kwargs.num_frames = 4
    c.dataset_kwargs.cache_dir = str(tmp_path_factory.mktemp("cache"))
    c.voxel_size = 0.4
    c.point_range = RANGE
    c.model.m = 8
    c.model.layers = (8, 12)
    c.model.block_reps = 1
    c.model.unet_layers = (1, 2)
    c.batch_size = 2
    c.num_workers = 0
    c.shape_warmup_batches = 1
    model_cfg = common.model_config(c)
    variables = init_variables(model_cfg, 0)
    ds = WithFarPoints(common.make_dataset(c, "train"))
    return c, model_cfg, variables, ds


def test_far_point_gets_its_clamped_voxels_prediction(setup):
    c, model_cfg, variables, ds = setup
    for i, probs in evaluate.predict_frames(c, model_cfg, variables, ds):
        frame = ds[i]
        assert probs.shape == (frame.points.shape[0], model_cfg.classes)
        np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)      # no padding-row zeros
        outside = ~((frame.points[:, :3] >= RANGE[:3]) & (frame.points[:, :3] <= RANGE[3:])).all(1)
        assert outside.sum() > 10        # the synthetic scan reaches beyond +-8 m as well
        np.testing.assert_array_equal(probs[-2], probs[-1])


def test_confusion_counts_every_labelled_point_once(setup):
    c, model_cfg, variables, ds = setup
    result = evaluate.evaluate(c, model_cfg, variables, ds)
    labelled = sum(int((ds[i].labels != ds.info.ignore_label).sum()) for i in range(len(ds)))
    assert int(result["confusion"].sum()) == labelled


def test_tta_votes_apply_the_full_training_transform(setup):
    """TTA vote v = the training transform with the flip fixed to v % 4, translation included."""
    from sfpnet_jax.data import pipeline as input_pipeline

    c, model_cfg, _, ds = setup
    c = c.copy_and_resolve_references()
    c.point_range = ()
    c.augment.rotate_z = False
    c.augment.scale_min = c.augment.scale_max = 1.0
    c.augment.translate_std = 2.0

    def mean_xyz(vote, tta):
        batch, _ = next(iter(input_pipeline.eval_batches(ds, c, model_cfg, 1, vote=vote, tta=tta)))
        valid = np.asarray(batch.valid[0])
        return np.asarray(batch.positions[0])[valid].mean(0)

    plain = mean_xyz(0, False)
    shift0 = mean_xyz(0, True) - plain               # flip 0: a pure translation
    assert np.abs(shift0).max() > 0.05, shift0
    assert abs(shift0[2]) > 1e-3                      # z translated too (no flip/scale touch z)
    v3 = mean_xyz(3, True)                            # flip 3: x and y negated, then translated
    assert abs(v3[2] - plain[2]) > 1e-3 and not np.isclose(v3[2] - plain[2], shift0[2])
