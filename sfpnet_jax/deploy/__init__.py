"""Deployment: a trained SFPNet as exported programs (:mod:`~.export`) and a runtime that needs
neither Flax nor the model code (:class:`~.runtime.Segmenter`).

``from sfpnet_jax.deploy import Segmenter`` imports the runtime only (NumPy, JAX, the library's
host voxelization and table code); the export side is ``sfpnet_jax.deploy.export``.
"""

from sfpnet_jax.deploy.runtime import ExportError, Segmenter, SkippedFrame

__all__ = ["Segmenter", "ExportError", "SkippedFrame"]
