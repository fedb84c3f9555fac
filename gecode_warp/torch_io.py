"""The files this package writes with `torch.save` (checkpoints, RAE encoders): atomic writes, and reads with errors
that name them."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import torch


def load_saved(path: str | Path, keys: Sequence[str], kind: str, description: str, weights_only: bool = True) -> dict:
  """The dict saved at `path` (tensors on the CPU), which must hold `keys`.

  Raises FileNotFoundError ("no {kind} at {path}") if there is no file, and ValueError naming the path if torch
  cannot read it ("is not a readable {kind}") or it lacks some of `keys` ("is not {description}: it lacks ...").
  """
  if not Path(path).is_file():
    raise FileNotFoundError(f"no {kind} at {path}")
  try:
    saved = torch.load(path, map_location="cpu", weights_only=weights_only)
  except Exception as e:  # truncated files, other formats: torch raises RuntimeError, UnpicklingError, EOFError...
    raise ValueError(f"{path} is not a readable {kind} ({type(e).__name__}: {e})") from e
  missing = [k for k in keys if not isinstance(saved, dict) or k not in saved]
  if missing:
    raise ValueError(f"{path} is not {description}: it lacks {', '.join(missing)}")
  return saved


def file_sha256(path: str | Path) -> str:
  """The SHA-256 hex digest of the file at `path` (a checkpoint records its encoder's)."""
  return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_atomic(obj, path: str | Path) -> Path:
  """`torch.save(obj)` to `path` atomically and durably: a temporary file beside it, flushed to disk, then renamed
  over it (a crash or power loss leaves the old file or the new one, never a part)."""
  path = Path(path)
  tmp = path.with_name(path.name + ".tmp")
  with open(tmp, "wb") as f:
    torch.save(obj, f)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)
  return path
