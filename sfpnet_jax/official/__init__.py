"""The authors' PyTorch SFPNet: their checkpoints in this model, and parity with their outputs.

* :mod:`~sfpnet_jax.official.state_dict`: reading a ``state_dict`` (``.pth``/``.npz``,
  DataParallel's ``module.`` prefix) and :class:`~sfpnet_jax.official.state_dict.CheckpointMismatch`.
* :mod:`~sfpnet_jax.official.config`: the network's constructor arguments inferred from a
  state_dict, where two configs build different networks, the config to load with.
* :mod:`~sfpnet_jax.official.convert`: their names and layouts <-> this model's variables, both
  ways, strict (unknown, missing and mis-shaped entries are one readable error).
* :mod:`~sfpnet_jax.official.parity`: operator, network and training-step checks against their
  reference vectors, one comparison rule and one record type (:class:`~sfpnet_jax.official.parity.Check`).

Layering: ``state_dict`` -> ``config`` -> ``convert`` use only the model and the sparse engine;
``parity`` also runs the training loop's step (its training-mode check is a check of that step).
Saving converted variables is a checkpoint format: :func:`sfpnet_jax.train.checkpoint.save_converted`.
"""
