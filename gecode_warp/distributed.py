"""Data-parallel helpers (torch.distributed): no-ops in a single process.

`torchrun --nproc-per-node G -m gecode_warp.train ...` starts G ranks; each owns its own block of
worlds on its own device. Gradients are averaged over ranks, running moments and advantage
statistics are summed over ranks, and the Morphogene update sees every rank's episodes, so all
ranks keep identical networks, normalisers and anchors. NCCL on CUDA, gloo on CPU.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

from .devices import default_device


def active() -> bool:
  return dist.is_available() and dist.is_initialized()


def rank() -> int:
  return dist.get_rank() if active() else 0


def world_size() -> int:
  return dist.get_world_size() if active() else 1


def setup(device: str | None) -> str | None:
  """Join the process group when launched by torchrun (WORLD_SIZE > 1); returns this rank's device."""
  if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or active():
    return device
  cuda = (device or default_device()).startswith("cuda")
  dist.init_process_group("nccl" if cuda else "gloo")
  if cuda:
    local = int(os.environ.get("LOCAL_RANK", "0"))
    torch.cuda.set_device(local)
    return f"cuda:{local}"
  return "cpu"


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
  """Sum `t` over ranks, in place (returned for chaining)."""
  if active():
    dist.all_reduce(t)
  return t


def min_over_ranks(value: int, device: torch.device) -> int:
  if not active():
    return value
  t = torch.tensor([value], device=device)
  dist.all_reduce(t, op=dist.ReduceOp.MIN)
  return int(t)


def average_gradients(params: list[torch.Tensor]) -> None:
  """Average the gradients of `params` over ranks (one flat all-reduce)."""
  if not active():
    return
  for p in params:  # a stack this rank's minibatch did not use still joins the reduction
    if p.grad is None:
      p.grad = torch.zeros_like(p)
  grads = [p.grad for p in params]
  flat = torch.cat([g.flatten() for g in grads])
  dist.all_reduce(flat)
  flat /= world_size()
  offset = 0
  for g in grads:
    g.copy_(flat[offset : offset + g.numel()].view_as(g))
    offset += g.numel()


def broadcast_state(module: torch.nn.Module) -> None:
  """Give every rank rank 0's parameters and buffers."""
  if active():
    for t in list(module.parameters()) + list(module.buffers()):
      dist.broadcast(t.data, 0)


def gather_cat(t: torch.Tensor) -> torch.Tensor:
  """Concatenate the equally shaped `t` of all ranks along dim 0."""
  if not active():
    return t
  parts = [torch.empty_like(t) for _ in range(world_size())]
  dist.all_gather(parts, t.contiguous())
  return torch.cat(parts)


def gather_objects(obj) -> list:
  """Every rank's `obj` (picklable), in rank order."""
  if not active():
    return [obj]
  out = [None] * world_size()
  dist.all_gather_object(out, obj)
  return out
