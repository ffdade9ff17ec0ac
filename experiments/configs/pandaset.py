"""PandaSet, PandarGT only (the paper's solid-state benchmark), 13 classes."""

from experiments.configs import base


def get_config():
    c = base.get_config()
    c.dataset = "pandaset"
    c.voxel_size = 0.05
    c.voxel_max = 120000
    # False: a pickled frame (.pkl.gz/.pkl, which runs code when read) is an error; the frames
    # converted by experiments.convert_pandaset (NN.npz) are read either way (docs/datasets.md)
    c.dataset_kwargs.allow_pickle = True
    return c
