"""Cross-sensor generalisation (``python -m experiments.generalize``): the synthetic config with
the small model of ``ablate.py``, 30 steps and 40 frames (32 train / 8 val) per scan pattern, and
the ``generalize`` block (the patterns trained and tested)."""

import ml_collections

from experiments.configs import ablate, synthetic


def get_config() -> ml_collections.ConfigDict:
    c = synthetic.get_config()
    c.model.update(ablate.SMALL_MODEL)
    c.num_train_steps = 30
    c.checkpoint_every_steps = 20
    c.dataset_kwargs.num_frames = 40
    c.generalize = ml_collections.ConfigDict(dict(patterns=("spinning", "solid_state", "hybrid_solid")))
    return c
