"""Self time of a torch profiler event, each kernel counted once (shared by env_profile.py and update_profile.py)."""

from __future__ import annotations

from torch.autograd import DeviceType


def self_us(event, cuda: bool) -> float:
  """Self time in us of a profiler event (`FunctionEvent` or `FunctionEventAvg`). On CUDA, device-side events only
  (kernels, copies, fills), as torch's `_build_table` sums them: an operator's self device time is that of the kernels
  it launched, which are events of their own too, so operators and user annotations count 0. On the CPU, operators'
  self CPU time (children excluded)."""
  if not cuda:
    return event.self_cpu_time_total
  if event.device_type != DeviceType.CUDA or event.is_user_annotation:
    return 0.0
  return event.self_device_time_total
