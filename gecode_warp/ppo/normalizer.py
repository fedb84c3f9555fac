"""Running normalisers of BodyGen's recipe [12.3], as torch modules (their state checkpoints).

* `ObservationNorm`: one normaliser of width D shared by all stages and rows:
  (x - mean) / (std + 1e-8), clipped to +-10; the identity until its first update.
* `ReturnScale`: a scalar return tracker that divides by std (no mean subtraction, no clip).
Both update with batched (Chan et al.) running moments; no host synchronisation.
"""

from __future__ import annotations

import torch
from torch import nn

from .. import distributed

EPS = 1e-8
CLIP = 10.0


class _RunningMoments(nn.Module):
  def __init__(self, shape: tuple[int, ...]):
    super().__init__()
    self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
    self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
    self.register_buffer("count", torch.zeros((), dtype=torch.float64))

  def update(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> None:
    """Fold samples x [M, *shape] (rows with weight 0 are ignored; weight [M] in {0, 1}).

    Under torch.distributed the batch moments are summed over ranks, so all ranks agree."""
    x = x.to(torch.float64)
    w = torch.ones(x.shape[0], dtype=torch.float64, device=x.device) if weight is None else weight.to(torch.float64)
    w = w.reshape((-1,) + (1,) * (x.dim() - 1))
    x = torch.where(w > 0, x, 0.0)  # rows left out may be non-finite
    n = w.sum().reshape(1)
    sums = torch.cat([n, (w * x).sum(0).reshape(-1), (w * x * x).sum(0).reshape(-1)])
    sums = distributed.all_reduce_sum(sums)
    k = self.mean.numel()
    n = sums[0]
    batch_mean = (sums[1 : 1 + k] / n.clamp_min(EPS)).view_as(self.mean)
    batch_var = (sums[1 + k :] / n.clamp_min(EPS)).view_as(self.mean) - batch_mean**2
    batch_var = batch_var.clamp_min(0.0)
    total = self.count + n
    delta = batch_mean - self.mean
    new_mean = self.mean + delta * n / total.clamp_min(EPS)
    m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total.clamp_min(EPS)
    keep = n > 0
    self.mean.copy_(torch.where(keep, new_mean, self.mean))
    self.var.copy_(torch.where(keep, m2 / total.clamp_min(EPS), self.var))
    self.count.copy_(total)

  @property
  def std(self) -> torch.Tensor:
    return self.var.sqrt()


class ObservationNorm(_RunningMoments):
  """Normaliser of limb observation rows [..., D] (float32 in, float32 out)."""

  def __init__(self, width: int):
    super().__init__((width,))

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    normed = ((x - self.mean.float()) / (self.std.float() + EPS)).clamp(-CLIP, CLIP)
    return torch.where(self.count > 0, normed, x)


class ReturnScale(_RunningMoments):
  """Scalar return tracker: `scale(g) = g / std`, `unscale(v) = v * std`.

  It starts from a prior of one observation with variance 1, so a first epoch with a handful of
  identical targets (a few finished episodes) cannot drive std to 0 and the targets to infinity.
  """

  def __init__(self):
    super().__init__(())
    self.count.fill_(1.0)

  def scale(self, g: torch.Tensor) -> torch.Tensor:
    return g / (self.std.to(g.dtype) + EPS)

  def unscale(self, v: torch.Tensor) -> torch.Tensor:
    return v * (self.std.to(v.dtype) + EPS)
