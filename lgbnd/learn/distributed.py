"""Training on several processes: ``lgbnd train`` under ``torchrun`` (gloo on CPUs, NCCL on GPUs).

One run, several ranks. ``--batch`` stays the global batch: every rank draws the same shuffled window
stream and keeps its share of each batch (:func:`share`; dynamics windows dealt by expected cost), so
the ranks together train on exactly the windows one process would. Each rank's loss is weighted by
what it averages over (particles, windows or cells), and the summed gradients are divided by the
total weight, so a step takes the gradient one process takes on the whole batch (up to float
summation order), not the mean of the ranks' means. Rank 0 alone writes checkpoints,
``train_log.csv`` and the progress bar; every rank resumes from the latest checkpoint, so ``out``
must be one folder all ranks see.

Without ``torchrun`` (or with one rank) none of this runs: the loop is the single-process one.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

TORCHRUN_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


def launched_world() -> tuple[int, int, int]:
    """(rank, world size, local rank) as ``torchrun`` sets them in the environment; (0, 1, 0) without it."""
    if not all(v in os.environ for v in TORCHRUN_VARIABLES):
        return 0, 1, 0
    rank, world, local = (int(os.environ[v]) for v in TORCHRUN_VARIABLES)
    return rank, world, local


def start(device: str) -> str:
    """Join the process group ``torchrun`` launched this process in (no-op for one rank or none).

    Returns the device this rank trains on: "cuda" stays "cuda" and means this rank's GPU
    (``LOCAL_RANK``), so the recorded recipe does not depend on the rank.
    """
    rank, world, local = launched_world()
    if world <= 1 or dist.is_initialized():
        return device
    cuda = device.startswith("cuda")
    if cuda:
        if device != "cuda":
            raise ValueError(f"--device {device}: under torchrun each rank takes the GPU of its LOCAL_RANK; "
                             "give --device cuda")
        if not torch.cuda.is_available() or torch.cuda.device_count() <= local:
            raise ValueError(f"--device cuda: rank {rank} needs GPU {local}, this machine has "
                             f"{torch.cuda.device_count() if torch.cuda.is_available() else 'no usable'} GPUs")
        torch.cuda.set_device(local)
    dist.init_process_group("nccl" if cuda else "gloo", rank=rank, world_size=world)
    return device


def stop() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def world() -> tuple[int, int]:
    """(rank, world size) of the running process group; (0, 1) outside one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main() -> bool:
    return world()[0] == 0


def check_batch(batch: int) -> None:
    rank, size = world()
    if batch % size:
        raise ValueError(f"--batch {batch} is the global batch and must divide by the {size} ranks "
                         f"(each takes batch / {size} windows)")


def share(windows: list, cost=None) -> list:
    """This rank's windows of a global batch (all of them for one rank).

    Without ``cost``: every ``world``-th window, from its rank on. With ``cost`` (window -> its expected
    compute), the largest first, each to the least loaded rank (ties to the lower rank), in batch order
    within a rank. A step lasts as long as its slowest rank, and a dynamics window's cost varies tenfold
    with how much of the bed moves: an even count of windows left the ranks 48 ms of a 109 ms step
    apart. Every rank computes the same split from the same windows; together they hold the whole batch.
    """
    rank, size = world()
    if size == 1:
        return windows
    if cost is None:
        return windows[rank::size]
    costs = [float(cost(w)) for w in windows]
    loads, mine = [0.0] * size, []
    for i in sorted(range(len(windows)), key=lambda i: (-costs[i], i)):
        least = min(range(size), key=lambda r: (loads[r], r))
        loads[least] += costs[i]
        if least == rank:
            mine.append(i)
    return [windows[i] for i in sorted(mine)]


def _device_of(params: list[torch.Tensor]) -> torch.device:
    return params[0].device if params else torch.device("cpu")


def broadcast_parameters(params: list[torch.Tensor]) -> None:
    """Rank 0's weights on every rank (seeded initialisations agree already; this makes it certain)."""
    with torch.no_grad():
        for p in params:
            dist.broadcast(p.data, src=0)


def reduce_gradients(params: list[torch.Tensor], loss: torch.Tensor | None, weight: float) -> tuple[float, float]:
    """Replace each parameter's gradient by the weight-averaged gradient of all ranks.

    ``loss`` is this rank's mean loss over ``weight`` items (None: it had nothing to learn from this step).
    Returns (global loss, total weight). A parameter no rank gave a gradient keeps None, as in one
    process (Adam skips it rather than stepping on zero). The weights, losses and which parameters have a
    gradient are summed in float64; the gradients in their own dtype, in one flat buffer whose slices become
    the new gradients (a float64 copy of them cost ~2 ms a step for the GNN, half the all-reduce itself).
    """
    device = _device_of(params)
    local = 0.0 if loss is None else float(loss.detach()) * weight
    head = torch.tensor([weight, local, *(p.grad is not None for p in params)], dtype=torch.float64, device=device)
    dist.all_reduce(head)
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params]) \
        if params else torch.zeros(0, device=device)
    flat.mul_(weight)
    dist.all_reduce(flat)
    total, loss_sum = float(head[0]), float(head[1])
    if total == 0:
        return float("nan"), 0.0
    flat.div_(total)
    at = 0
    for p, got in zip(params, head[2:].tolist()):
        n = p.numel()
        p.grad = flat[at:at + n].view(p.shape) if got > 0 else None
        at += n
    return loss_sum / total, total


def gathered_metrics(metrics: dict, took_step: bool) -> dict:
    """The ranks' logged metrics averaged over the ranks that took the step (each has batch / world windows:
    per-window metrics are the batch's; a ratio such as recall is the mean of the ranks')."""
    rows = [None] * world()[1]
    dist.all_gather_object(rows, metrics if took_step else None)
    rows = [r for r in rows if r]
    return {k: sum(r[k] for r in rows) / len(rows) for k in (rows[0] if rows else {})}


def check_same_weights(params: list[torch.Tensor], where: str) -> None:
    """Refuse to go on when the ranks' weights differ (they take identical steps, so they never should)."""
    with torch.no_grad():
        digest = torch.stack([p.double().abs().sum() for p in params]).sum().reshape(1) if params else \
            torch.zeros(1, dtype=torch.float64)
        low, high = digest.clone(), digest.clone()
        dist.all_reduce(low, op=dist.ReduceOp.MIN)
        dist.all_reduce(high, op=dist.ReduceOp.MAX)
    if float(low) != float(high):
        raise RuntimeError(f"{where}: the ranks' weights differ ({float(low)!r} against {float(high)!r})")


def barrier() -> None:
    if world()[1] > 1:
        dist.barrier()
