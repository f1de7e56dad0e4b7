"""Training EndoMatcher: the progressive, multi-objective schedule of the paper (Sec. III-B2, IV-A).

The recipe is a TOML file (:class:`TrainConfig`): ``[model]``, ``[data]``, ``[loss]`` and a list of
``[[stages]]``, each with its own label types or domains, epochs, batch size, learning rate and
schedule, backbone freezing and MGDA settings. ``pipelines/train_paper.toml`` is the paper's.

Modules, in the order data flows through them: ``augment`` (resize, warps and photometric jitter of
a pair); ``dataset`` (:class:`DataConfig`, :class:`PairDataset`: a shard pair as training tensors, the
split by source sequence); ``samplers`` (the domain-balanced batch sampler, validation batches);
``config`` (the recipe, :class:`RunOptions`); ``distributed`` (device and process set-up, rank
agreement); ``data`` (stage data: split, balanced sampler and loaders of one stage); ``optim``
(optimiser and schedule); ``step`` (:class:`MGDAState` and :func:`train_step`, one optimiser step
with or without MGDA); ``validation`` (:func:`validate`, PCK per domain); ``loop`` (checkpoint state,
:class:`Trainer` with the stage and epoch loops, resume and logging, and :func:`train`). This package
re-exports their public names.

MGDA (see docs/training.md): every domain in a (global) batch is a task. Per-task losses are the
means of the kept per-point losses of each domain; per-task gradients are taken over every trainable
parameter (encoder and decoder: EndoMatcher has no task-specific part, and the authors did the
same); Sener-Koltun min-norm weights every ``mgda_every`` steps, reused in between. The step's
gradient is then ``sum_d w_d g_d`` built from the per-task gradients already computed; each task's
gradient comes from a forward and backward pass of its own domain's samples (exact: no sample
affects another's loss, and clipping acts within a domain), so a solve step costs about one ordinary
step. Under DDP the per-task gradients
are all-reduced (each rank's sum over its points, divided by the global point count), which gives
exactly the gradients of the global batch; ordinary steps go through DDP with the loss scaled so
that DDP's averaging also yields the global ``sum_d w_d L_d``. A stage's ``accumulate = N`` feeds each
batch as N micro-batches with the same gradient (kept points and their counts are fixed for the whole
batch first); the recipe's ``checkpointing`` switches on activation checkpointing in the model.

Run with ``endomix train`` or, for several processes, ``torchrun --nproc_per_node N -m endomix train``
(same options). Randomness: the sampler and the items derive from ``(seed, epoch, ...)``, the global
torch generator is re-seeded from ``(seed, global step, rank)`` before every step; so a run resumed
from ``last.pt`` continues exactly as if it had never stopped.
"""


from matcher.checkpoint import load_model_from_checkpoint
from matcher.train.augment import AugmentConfig
from matcher.train.config import (
    SELECT_METRIC,
    ModelSection,
    RunOptions,
    StageConfig,
    TrainConfig,
    config_json,
    load_train_config,
    model_config,
)
from matcher.train.data import StageData, build_stage_data
from matcher.train.dataset import DataConfig, PairDataset, split_by_source
from matcher.train.distributed import (
    DistContext,
    all_reduce_sum,
    check_ranks_agree,
    init_distributed,
    parameter_fingerprint,
    resolve_device,
    shutdown_distributed,
)
from matcher.train.loop import Progress, Trainer, TrainResult, train, training_state
from matcher.train.optim import build_optimizer, build_scheduler, lr_factor, set_backbone_frozen, trainable_parameters
from matcher.train.samplers import DomainBalancedBatchSampler, ShardedSequentialSampler
from matcher.train.step import MGDAState, StepContext, StepResult, train_step
from matcher.train.validation import validate

__all__ = [
    "AugmentConfig",
    "DataConfig",
    "DistContext",
    "DomainBalancedBatchSampler",
    "MGDAState",
    "ModelSection",
    "PairDataset",
    "Progress",
    "RunOptions",
    "SELECT_METRIC",
    "ShardedSequentialSampler",
    "StageConfig",
    "StageData",
    "StepContext",
    "StepResult",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "all_reduce_sum",
    "build_optimizer",
    "build_scheduler",
    "build_stage_data",
    "check_ranks_agree",
    "config_json",
    "init_distributed",
    "shutdown_distributed",
    "split_by_source",
    "load_model_from_checkpoint",
    "load_train_config",
    "lr_factor",
    "model_config",
    "parameter_fingerprint",
    "resolve_device",
    "set_backbone_frozen",
    "train",
    "train_step",
    "trainable_parameters",
    "training_state",
    "validate",
]
