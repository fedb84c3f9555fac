"""CUDA graphs of the PPO update's single-stage minibatch steps.

Each pass of the update is ordered by stage, so all but at most two of its minibatches hold states of one stage only.
Such a minibatch has fixed shapes, and its whole step (critic and actor forward, backward, gradient clip, Adam) is
captured once per stage and replayed: eagerly, its few hundred small kernels cost more in launches than in work. The
minibatch's states are gathered into the stage's static buffers before each replay, and the step accumulates its
losses into a tensor that outlives the graph. The first `WARMUP` minibatches of each stage run eagerly on a side
stream, as capture requires; mixed-stage minibatches always run eagerly.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
  from .bodygen import Batch

WARMUP = 3
Parts = list[tuple[int, int, int]]


class MinibatchGraphs:
  """One captured step per stage, for minibatches of `size` states all in that stage (CUDA only).

  Args:
    step: the eager minibatch step, `step(minibatch, parts)` with parts [(stage, start, stop)]; it must only read its
      inputs from the minibatch, keep its outputs in tensors it updates in place, and not sync with the host.
    size: the minibatch size.
  """

  def __init__(self, step: Callable[[Batch, Parts], None], size: int):
    self.step, self.size = step, size
    self.clear()

  def clear(self) -> None:
    """Forget every capture (needed once tensors a step reads or writes, e.g. optimiser states, are replaced)."""
    self.buffers: dict[int, Batch] = {}
    self.graphs: dict[int, torch.cuda.CUDAGraph] = {}
    self.warmed: dict[int, int] = {}

  def run(self, stage: int, batch: Batch, idx: torch.Tensor) -> None:
    """Step on `batch.take(idx)` ([size] int64 indices of states all in `stage`), replaying once captured."""
    if stage in self.buffers:
      for name, buffer in self.buffers[stage].__dict__.items():
        torch.index_select(getattr(batch, name), 0, idx, out=buffer)
    else:
      self.buffers[stage] = batch.take(idx)
    if stage in self.graphs:
      self.graphs[stage].replay()
      return
    parts = [(stage, 0, self.size)]
    minibatch = self.buffers[stage]
    warmed = self.warmed.get(stage, 0)
    if warmed < WARMUP:
      main, side = torch.cuda.current_stream(), torch.cuda.Stream()
      side.wait_stream(main)
      with torch.cuda.stream(side):
        self.step(minibatch, parts)
      main.wait_stream(side)
      self.warmed[stage] = warmed + 1
      return
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
      self.step(minibatch, parts)
    graph.replay()
    self.graphs[stage] = graph
