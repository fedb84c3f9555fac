"""The torch devices Warp simulates on, and the default one (torch only: no Warp or MuJoCo import)."""

import torch


def default_device() -> str:
  """ "cuda" when torch sees a GPU, else "cpu": the default of every CLI and benchmark."""
  return "cuda" if torch.cuda.is_available() else "cpu"


def simulation_device(device: str | torch.device) -> torch.device:
  """`device` as a torch device Warp simulates on (cuda with its index); ValueError names a device that is not one."""
  try:
    dev = torch.device(device)
  except RuntimeError:  # not a torch device string
    dev = None
  if dev is None or dev.type not in ("cpu", "cuda"):
    raise ValueError(f"device must be cpu or cuda[:index] (the devices Warp simulates on), got {str(device)!r}")
  if dev.type == "cuda" and not torch.cuda.is_available():
    raise ValueError(f"device {str(device)!r}: torch.cuda.is_available() is False (torch {torch.__version__})")
  if dev.type == "cpu":
    return torch.device("cpu")  # "cpu:0" is the same device, and tensors made on it say "cpu"
  return torch.device("cuda", torch.cuda.current_device()) if dev.index is None else dev
