"""The library's base class for errors caused by the user's input, not by a bug.

Every error raised on purpose for bad data, files or arguments derives from
:class:`UserInputError` (``DatasetError``, ``VoxelizationError``,
``CheckpointMismatch``, ``CapacityError``). The commands print these as
``error: <message>`` with exit code 2 and no traceback (:mod:`sfpnet_jax.cli`);
anything else keeps its traceback. Dependency-free so that every module can
import it.
"""

from __future__ import annotations


class UserInputError(ValueError):
    """Bad input (data, files, arguments); the message says what and where."""


class ConfigError(UserInputError):
    """A config field holds a value that cannot run (re-exported by
    :mod:`sfpnet_jax.train.validate`)."""
