"""Normalisers: running moments against numpy, masking, identity before the first update."""

import numpy as np
import torch

from gecode_warp.ppo.normalizer import ObservationNorm, ReturnScale


def test_running_moments_match_numpy_over_batches_and_ignore_masked_rows():
  norm = ObservationNorm(3)
  x = torch.randn(50, 3) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([0.0, 3.0, -2.0])
  assert torch.equal(norm(x), x)  # identity until the first update
  keep = torch.rand(50) > 0.3
  garbage = torch.where(keep[:, None], x, float("nan"))  # masked rows may hold anything
  norm.update(garbage[:20], keep[:20])
  norm.update(garbage[20:], keep[20:])
  ref = x[keep].double().numpy()
  np.testing.assert_allclose(norm.mean.numpy(), ref.mean(0), rtol=1e-10, atol=1e-10)
  np.testing.assert_allclose(norm.var.numpy(), ref.var(0), rtol=1e-10)
  expected = ((x[:5].double().numpy() - ref.mean(0)) / (ref.std(0) + 1e-8)).clip(-10, 10)
  np.testing.assert_allclose(norm(x[:5]).numpy(), expected, rtol=1e-5, atol=1e-5)


def test_return_scale_divides_by_std_only():
  scale = ReturnScale()
  g = torch.tensor([1.0, 2.0, 3.0, 10.0])
  scale.update(g)
  m, v = g.double().mean().item(), g.double().var(unbiased=False).item()
  # the prior (one observation, mean 0, variance 1) pooled with the batch of 4
  std = np.sqrt((1.0 + 4 * v + 4 / 5 * m**2) / 5)
  torch.testing.assert_close(scale.scale(g), g / (std + 1e-8))
  torch.testing.assert_close(scale.unscale(scale.scale(g)), g)
  identical = ReturnScale()
  identical.update(torch.full((6,), 1000.0))
  assert identical.std.item() > 100.0  # a few identical targets do not collapse the scale


def test_observations_far_from_the_mean_are_clipped_to_ten_stds():
  """99 zeros and a one: mean 0.01, variance 0.01 - 0.01^2 = 0.0099. 1000 is (1000 - 0.01) / 0.0995 ~ 1e4 stds
  out, clipped to +10 (-1000 to -10); 0.5 is (0.5 - 0.01) / sqrt(0.0099) ~ 4.92 stds, inside the clip."""
  norm = ObservationNorm(1)
  norm.update(torch.tensor([[0.0]] * 99 + [[1.0]]))
  torch.testing.assert_close(norm.var, torch.tensor([0.0099], dtype=torch.float64))
  out = norm(torch.tensor([[1000.0], [-1000.0], [0.5]]))
  torch.testing.assert_close(out[:, 0], torch.tensor([10.0, -10.0, 0.49 / np.sqrt(0.0099)], dtype=torch.float32))


def test_a_constant_feature_normalises_to_zero_not_nan():
  """Three float64 samples of 0.1: in float64 E[x^2] - E[x]^2 rounds to -1.7e-18, which must be clamped to a variance
  of exactly 0 (a negative one has a NaN std). Then x = 0.1 is 0 / (0 + 1e-8) = 0 stds from the mean, and x = 0.2 is
  0.1 / 1e-8 = 1e7 stds out, clipped to 10 (with no epsilon 0 / 0 would be NaN)."""
  norm = ObservationNorm(1)
  norm.update(torch.full((3, 1), 0.1, dtype=torch.float64))
  assert norm.var.item() == 0.0
  assert norm(torch.tensor([[0.1], [0.2]]))[:, 0].tolist() == [0.0, 10.0]


def test_an_all_masked_update_leaves_the_normaliser_untouched():
  """Rows with weight 0 are ignored, so a batch of only such rows changes nothing: the fresh normaliser keeps mean 0,
  variance 1 and count 0 (and stays the identity); a later batch [1, 3] then gives mean 2 and variance 1 exactly."""
  norm = ObservationNorm(2)
  norm.update(torch.full((4, 2), float("nan")), torch.zeros(4))
  assert norm.mean.tolist() == [0.0, 0.0] and norm.var.tolist() == [1.0, 1.0] and norm.count.item() == 0.0
  x = torch.tensor([[5.0, -7.0]])
  assert torch.equal(norm(x), x)
  norm.update(torch.tensor([[1.0, 1.0], [3.0, 3.0]]))
  assert norm.mean.tolist() == [2.0, 2.0] and norm.var.tolist() == [1.0, 1.0] and norm.count.item() == 2.0


def test_one_sample_ends_the_identity():
  """After one valid row x0 = 2 (count 1, mean 2, variance 0) the normaliser is no longer the identity: 2 maps to
  0 / 1e-8 = 0 and 3 to 1 / 1e-8 stds, clipped to 10 (a masked second row does not count)."""
  norm = ObservationNorm(1)
  norm.update(torch.tensor([[2.0], [float("inf")]]), torch.tensor([1.0, 0.0]))
  assert norm.count.item() == 1.0 and norm.mean.item() == 2.0 and norm.var.item() == 0.0
  assert norm(torch.tensor([[2.0], [3.0]]))[:, 0].tolist() == [0.0, 10.0]


def test_return_unscale_inverts_scale_exactly_in_float64():
  """`unscale` multiplies by the same std + 1e-8 that `scale` divides by, so a float64 round trip returns the targets
  to within rounding (1e-12), not only to the 1e-8 / std ~ 3e-9 that a bare std would give."""
  scale = ReturnScale()
  g = torch.tensor([2.0, -4.0, 8.0, 16.0], dtype=torch.float64)
  scale.update(g)
  assert 2.0 < scale.std.item() < 10.0
  torch.testing.assert_close(scale.unscale(scale.scale(g)), g, rtol=1e-12, atol=0.0)
