"""Device-side loops that never synchronise with the host on CUDA.

`DeviceLoop(body)` runs `body` (Warp launches only, no torch allocations) while the int32
condition array it updates is non-zero. On CUDA, on a non-default stream, the loop is captured
once as a CUDA graph with a conditional while node and replayed; on the CPU device, or on the
legacy default CUDA stream (which cannot be captured), `wp.capture_while` runs it eagerly and
reads the condition on the host.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import warp as wp


class DeviceLoop:
  """while condition[0] != 0: body()  — on the device of `condition` ([1] int32 torch tensor)."""

  def __init__(self, condition: torch.Tensor, body: Callable[[], None]):
    if condition.dtype != torch.int32 or condition.numel() != 1:
      raise ValueError(f"condition must be a one-element int32 tensor, got {condition.dtype} {list(condition.shape)}")
    self.condition = condition
    self._cond_wp = wp.from_torch(condition)
    self._body = body
    self._graph = None

  def run(self) -> None:
    device = self.condition.device
    wp_device = "cpu" if device.type == "cpu" else f"cuda:{device.index or 0}"
    if device.type != "cuda":
      with wp.ScopedDevice(wp_device):
        wp.capture_while(self._cond_wp, self._body)
      return
    current = torch.cuda.current_stream(device)
    with wp.ScopedDevice(wp_device), wp.ScopedStream(wp.stream_from_torch(current)):
      if current == torch.cuda.default_stream(device):
        wp.capture_while(self._cond_wp, self._body)
        return
      if self._graph is None:
        saved = self.condition.clone()
        self._body()  # loads every kernel before the capture
        self.condition.copy_(saved)
        with wp.ScopedCapture() as capture:
          wp.capture_while(self._cond_wp, self._body)
        self._graph = capture.graph
      wp.capture_launch(self._graph)
