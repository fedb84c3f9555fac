"""`on_torch_stream`: order Warp launches with the torch work around them."""

from __future__ import annotations

from contextlib import contextmanager

import torch
import warp as wp


@contextmanager
def on_torch_stream(device: torch.device):
  """Scope Warp launches to the Warp device of torch `device` and, on CUDA, to torch's current stream there (the
  device's current Warp stream where it already wraps that stream, as inside `CoDesignEnv.step`)."""
  if device.type != "cuda":
    with wp.ScopedDevice("cpu"):
      yield
    return
  wp_device = wp.get_device(f"cuda:{device.index or 0}")
  torch_stream = torch.cuda.current_stream(device)
  stream = wp_device.stream
  if stream.cuda_stream != torch_stream.cuda_stream:
    stream = wp.stream_from_torch(torch_stream)
  with wp.ScopedDevice(wp_device), wp.ScopedStream(stream):
    yield
