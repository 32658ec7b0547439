"""Training in several processes with PyTorch's DistributedDataParallel (DDP).

``torchrun --nproc_per_node N -m bevgs.cli train ...`` (or ``bevgs train ... --nproc N``,
which starts torchrun itself) runs N copies of the command; torchrun's environment
(RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT) tells each which one it is.
``session`` joins the process group for the run: NCCL on CUDA, each process on
``cuda:LOCAL_RANK``; gloo on the CPU. What makes the N processes one run:

* ``--batch-size`` is the global batch. ``GlobalBatches`` draws each epoch's shuffle from
  (seed, epoch), as one process does, and cuts every global batch into N equal shares,
  share r for rank r: N processes see the batches one process sees.
* The loss is a mean over the global batch. Each process scales its loss by its share
  of the global count (``Task.loss_weight``: valid cells for geometry, images for
  texture) before DDP averages the gradients, so the shares need not hold the same
  number of valid cells (``global_means``).
* BatchNorm: on CUDA the layers become SyncBatchNorm, whose statistics are those of the
  global batch. PyTorch has no SyncBatchNorm on the CPU (it refuses CPU tensors, with
  any backend), so there each process normalises by its own share and a note says so
  (the BEV-GS geometry head uses GroupNorm; the encoders and the texture branch BatchNorm).
* Rank 0 alone writes the run (config, checkpoints, curves, run.json) and logs; the
  others are silent. Every rank loads the same checkpoint on resume and waits at a
  barrier after each checkpoint rank 0 writes.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import BatchSampler, RandomSampler, Sampler

#: The layers whose statistics are the batch's (what SyncBatchNorm replaces).
BATCHNORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)
#: How long a process waits for the others at a collective: rank 0 validates alone after
#: every epoch while the rest wait at the checkpoint barrier.
TIMEOUT = timedelta(minutes=60)


def world_size() -> int:
    """Processes in the run (1 without a process group)."""
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    """This process's rank (0 without a process group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def is_main() -> bool:
    """Whether this process writes the run and logs (rank 0)."""
    return rank() == 0


def launched_world() -> int:
    """WORLD_SIZE as torchrun set it (1 when not started by torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def require_group() -> None:
    """Refuse to train alone in a process torchrun started as one of several."""
    if launched_world() > 1 and world_size() == 1:
        raise RuntimeError(f"this process was started as one of {launched_world()} (WORLD_SIZE) but has not joined "
                           "their process group; train inside bevgs.train.distributed.session() (the CLI does)")


def main_only(log):
    """``log`` on rank 0, a function that prints nothing on the other ranks."""
    return log if is_main() else (lambda *args, **kwargs: None)


# ------------------------------------------------------------ process group


def process_device(name: str | torch.device = "auto") -> torch.device:
    """The device of this process: ``name`` (``resolve_device``), alone; under torchrun
    with several processes, CUDA means ``cuda:LOCAL_RANK``."""
    from ..device import resolve_device

    dev = resolve_device(name)
    if launched_world() == 1 or dev.type != "cuda":
        return dev
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if dev.index is not None and dev.index != local:
        raise ValueError(f"--device {name}: under torchrun each process uses cuda:LOCAL_RANK (this one "
                         f"cuda:{local}); pass --device cuda")
    if local >= torch.cuda.device_count():
        raise ValueError(f"LOCAL_RANK {local} but only {torch.cuda.device_count()} GPUs: start at most one process "
                         "per GPU (--nproc_per_node)")
    return torch.device("cuda", local)


def init(device: torch.device) -> None:
    """Join torchrun's process group: NCCL for a CUDA ``device``, gloo for the CPU."""
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", timeout=TIMEOUT, device_id=device)
    else:
        dist.init_process_group("gloo", timeout=TIMEOUT)


def cleanup() -> None:
    """Leave the process group (if this process joined one)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@contextmanager
def session(device: str | torch.device = "auto"):
    """Within this block the process is in torchrun's process group (when torchrun started
    several); yields this process's device. Alone, it only resolves ``device``."""
    dev = process_device(device)
    if launched_world() == 1 or world_size() > 1:
        yield dev
        return
    init(dev)
    try:
        yield dev
    finally:
        cleanup()


def barrier() -> None:
    """Wait until every process gets here (nothing to wait for alone)."""
    if world_size() > 1:
        dist.barrier()


def check_same(values: list[int], what: str) -> None:
    """Refuse to go on when the processes disagree on ``values`` (integers)."""
    if world_size() == 1:
        return
    t = torch.tensor(values, dtype=torch.float64, device=_collective_device())
    lo, hi = t.clone(), t.clone()
    dist.all_reduce(lo, op=dist.ReduceOp.MIN)
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    if not torch.equal(lo, hi):
        raise RuntimeError(f"the processes disagree on {what} (from {lo.tolist()} to {hi.tolist()}); every node "
                           "must see the same run folder (a shared file system)")


def _collective_device() -> torch.device:
    """Where a tensor must lie for a collective of this process group (NCCL: the GPU)."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


# ------------------------------------------------------------------ batches


def local_batch(global_batch: int, world: int) -> int:
    """Samples per process of a global batch of ``global_batch`` over ``world`` processes."""
    if global_batch % world:
        raise ValueError(f"--batch-size {global_batch} is the global batch, split evenly over the {world} "
                         f"processes: it must be divisible by {world}")
    return global_batch // world


def shuffle_seed(seed: int, epoch: int) -> int:
    """The seed of epoch ``epoch``'s shuffle: it depends only on (seed, epoch)."""
    return seed * 100003 + epoch


class GlobalBatches(Sampler[list[int]]):
    """This rank's share of each global batch of a seeded shuffle of ``n`` samples.

    The shuffle is ``RandomSampler`` + ``BatchSampler`` with ``generator`` seeded by
    ``shuffle_seed(seed, epoch)`` (``set_epoch``), what a DataLoader with ``shuffle=True``
    and that generator draws. Pass the same ``generator`` to the DataLoader: it draws
    its workers' base seed from it before the shuffle, as when it shuffled itself, so
    one process gets the batches of earlier versions. Each global batch is cut into
    ``world`` contiguous shares of equal size (the last short one, without ``drop_last``,
    as evenly as it goes); rank r gets share r.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1,
                 drop_last: bool = True):
        if n < world:
            raise ValueError(f"{n} training samples cannot be shared by {world} processes")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.rank, self.world, self.drop_last = rank, world, drop_last
        self.generator = torch.Generator()
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        self.generator.manual_seed(shuffle_seed(self.seed, epoch))

    def __iter__(self):
        order = RandomSampler(range(self.n), generator=self.generator)
        for batch in BatchSampler(order, self.batch_size, self.drop_last):
            size = len(batch)
            yield batch[size * self.rank // self.world:size * (self.rank + 1) // self.world]

    def __len__(self) -> int:
        return self.n // self.batch_size if self.drop_last else -(-self.n // self.batch_size)


def global_means(values: dict[str, float], weight: float) -> tuple[dict[str, float], float]:
    """The ``weight``-weighted means of ``values`` over all processes, and the total weight.

    ``weight`` is what this process's values average over (its valid cells, its images);
    a process with weight 0 adds nothing (a NaN it logs included)."""
    keys = sorted(values)
    t = torch.tensor([float(values[k]) * weight if weight else 0.0 for k in keys] + [float(weight)],
                     dtype=torch.float64, device=_collective_device())
    dist.all_reduce(t)
    total = float(t[-1])
    return {k: float(v) / total if total else 0.0 for k, v in zip(keys, t[:-1].tolist())}, total


# -------------------------------------------------------------------- model


def sync_batchnorm(model: nn.Module, device: torch.device) -> tuple[nn.Module, str | None]:
    """(``model`` with SyncBatchNorm for BatchNorm on CUDA, a note or None) under DDP. On the
    CPU the model is returned as it is, with a note when it has BatchNorm layers: PyTorch's
    SyncBatchNorm runs on GPUs only, so each process normalises by its own share. Alone:
    the model as it is."""
    has_bn = any(isinstance(m, BATCHNORMS) for m in model.modules())
    if world_size() == 1 or not has_bn:
        return model, None
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(model), None
    return model, ("note: on the CPU, BatchNorm layers normalise by each process's share of the batch "
                   "(SyncBatchNorm needs CUDA); the run is close to, not exactly, one process on the global batch")


class DistributedModel(DistributedDataParallel):
    """DDP whose attributes fall through to the wrapped model, so a task reads
    ``model.extra_inputs`` or ``model.bins`` as it does on the model itself."""

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name == "module":
                raise
            return getattr(self.module, name)


def wrap(model: nn.Module, device: torch.device) -> nn.Module:
    """``model`` in DDP (rank 0's weights broadcast to all), or ``model`` itself alone."""
    if world_size() == 1:
        return model
    return DistributedModel(model, device_ids=[device.index] if device.type == "cuda" else None)
