"""Device-side while loops.

`DeviceLoop(condition, body)` runs `body` (Warp launches) while the one-element int32 condition
it updates is non-zero, through `wp.capture_while`. On the CPU device that is a plain loop. On
CUDA the condition is read on the host after every iteration, which synchronises: a CUDA
conditional graph body may not allocate (measured on an H100 with Warp 1.19, with
`mujoco_warp.set_const` as the body: "Conditional body graph contains an unsupported operation
(memory allocation)"), and the body we run (TerrainCrosser's lift: kinematics and collision) is not
known to be allocation-free.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import warp as wp

from .streams import on_torch_stream


class DeviceLoop:
  """while condition[0] != 0: body()  — on the device of `condition` ([1] int32 torch tensor)."""

  def __init__(self, condition: torch.Tensor, body: Callable[[], None]):
    if condition.dtype != torch.int32 or condition.numel() != 1:
      raise ValueError(f"condition must be a one-element int32 tensor, got {condition.dtype} {list(condition.shape)}")
    self.condition = condition
    self._cond_wp = wp.from_torch(condition)
    self._body = body

  def run(self) -> None:
    with on_torch_stream(self.condition.device):
      wp.capture_while(self._cond_wp, self._body)
