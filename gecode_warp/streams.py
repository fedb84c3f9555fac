"""`on_torch_stream`: order Warp launches with the torch work around them."""

from __future__ import annotations

from contextlib import contextmanager

import torch
import warp as wp


@contextmanager
def on_torch_stream(device: torch.device):
  """Scope Warp launches to the Warp device of torch `device` and, on CUDA, to torch's current stream there."""
  if device.type != "cuda":
    with wp.ScopedDevice("cpu"):
      yield
    return
  stream = wp.stream_from_torch(torch.cuda.current_stream(device))
  with wp.ScopedDevice(f"cuda:{device.index or 0}"), wp.ScopedStream(stream):
    yield
