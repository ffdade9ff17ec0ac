"""Training utilities independent of the network: losses, metrics, optimizer,
checkpointing and logging."""

from sfpnet_jax.train.checkpoint import CheckpointManager, load_pytree, save_pytree
from sfpnet_jax.train.jsonsafe import jsonable
from sfpnet_jax.train.log_utils import (
    MetricWriter,
    ProgressBar,
    create_default_writer,
    format_eta,
    format_progress_line,
    read_jsonl,
    summary,
)
from sfpnet_jax.train.losses import softmax_focal_loss
from sfpnet_jax.train.metrics import (
    confusion_matrix,
    confusion_matrix_np,
    format_table,
    metrics_to_json,
    segmentation_metrics,
)
from sfpnet_jax.train.optim import (
    decay_mask,
    default_optimizer_config,
    make_optimizer,
    make_schedule,
)

__all__ = [
    "CheckpointManager",
    "MetricWriter",
    "ProgressBar",
    "confusion_matrix",
    "confusion_matrix_np",
    "create_default_writer",
    "decay_mask",
    "default_optimizer_config",
    "format_eta",
    "format_progress_line",
    "format_table",
    "jsonable",
    "load_pytree",
    "make_optimizer",
    "make_schedule",
    "metrics_to_json",
    "read_jsonl",
    "save_pytree",
    "segmentation_metrics",
    "softmax_focal_loss",
    "summary",
]
