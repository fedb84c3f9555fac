"""CUDA graphs of the PPO update's minibatch steps, one per set of stages a minibatch holds.

Each pass of the update is ordered by stage, so all but at most two of its minibatches hold states of one stage only,
and the others hold states of two or three consecutive stages. A minibatch has fixed shapes, and its whole step (critic
and actor forward, backward, gradient clip, Adam) is captured once per set of stages it holds and replayed: eagerly,
its few hundred small kernels cost more in launches than in work. A step on several stages must not depend on where
they meet in the minibatch, so it reads each state's stage from the minibatch (the learner's masked step). The
minibatch's states are gathered into the stage set's static buffers before each replay, and the step accumulates its
losses into a tensor that outlives the graph. The first `WARMUP` minibatches of each stage set run eagerly on a side
stream, as capture requires.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
  from .bodygen import Batch

WARMUP = 3
Parts = list[tuple[int, int, int]]
Stages = tuple[int, ...]


class MinibatchGraphs:
  """One captured step per set of stages, for minibatches of states in those stages (CUDA only).

  Args:
    step: the minibatch step, `step(minibatch, stages)` for a minibatch whose states are all in `stages` (ascending);
      it must only read its inputs from the minibatch (each state's stage included), keep its outputs in tensors it
      updates in place, and not sync with the host.
  """

  def __init__(self, step: Callable[[Batch, Stages], None]):
    self.step = step
    self.clear()

  def clear(self) -> None:
    """Forget every capture (needed once tensors a step reads or writes, e.g. optimiser states, are replaced)."""
    self.buffers: dict[Stages, Batch] = {}
    self.graphs: dict[Stages, torch.cuda.CUDAGraph] = {}
    self.warmed: dict[Stages, int] = {}

  def run(self, stages: Stages, batch: Batch, idx: torch.Tensor) -> None:
    """Step on `batch.take(idx)` (int64 indices of states all in `stages`, as many as the minibatch size), replaying
    once captured."""
    if stages in self.buffers:
      for name, buffer in self.buffers[stages].__dict__.items():
        torch.index_select(getattr(batch, name), 0, idx, out=buffer)
    else:
      self.buffers[stages] = batch.take(idx)
    if stages in self.graphs:
      self.graphs[stages].replay()
      return
    minibatch = self.buffers[stages]
    warmed = self.warmed.get(stages, 0)
    if warmed < WARMUP:
      main, side = torch.cuda.current_stream(), torch.cuda.Stream()
      side.wait_stream(main)
      with torch.cuda.stream(side):
        self.step(minibatch, stages)
      main.wait_stream(side)
      self.warmed[stages] = warmed + 1
      return
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
      self.step(minibatch, stages)
    graph.replay()
    self.graphs[stages] = graph
