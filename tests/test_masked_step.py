"""The minibatch step CUDA graphs capture for minibatches of several stages: each stage's networks on the whole
minibatch, every state keeping its own stage's outputs, against the eager step on each stage's slice."""

import pytest
import torch

from gecode_warp.ppo.bodygen import _parts


@pytest.mark.parametrize(("algo", "pack_rows"), [("bodygen", False), ("bodygen", True), ("gecode", True)])
def test_masked_step_matches_the_sliced_step(twin_learners, assert_same_networks, algo, pack_rows):
  """A minibatch of each set of stages in a crawler update's first pass (minibatches of 2-32 states), stepped masked
  by one learner and sliced by its twin: the same losses and the same networks after each step (the other stages'
  outputs add zero gradients; a single stage's step is the same either way)."""
  _, sliced, masked = twin_learners(algo, pack_rows=pack_rows)
  for _ in range(2):  # the second rollout's batch holds designs whichever learner this is
    sliced.collect()
    batch = sliced.build_batch()
  for name in ("obs_norm", "design_scale", "control_scale"):
    getattr(masked, name).load_state_dict(getattr(sliced, name).state_dict())
  key, orders = sliced.stage_orders(batch)
  counts = torch.bincount(key, minlength=4)[:3].tolist()
  order, rows = orders[0], batch.valid_rows.sum(1)
  spans = {}  # stages -> (indices, parts) of the first such minibatch of any size
  for size in range(2, 33):
    for lo in range(0, sum(counts) - size + 1, size):
      parts = _parts(counts, lo, lo + size)
      spans.setdefault(tuple(st for st, _, _ in parts), (order[lo : lo + size], parts))
  assert set(spans) == {(0,), (1,), (2,), (0, 1), (1, 2), (0, 1, 2)}
  if pack_rows:
    for ppo in (sliced, masked):
      ppo._set_capacity(max(int(rows[idx].sum()) for idx, _ in spans.values()))
  for idx, parts in spans.values():
    mb = batch.take(idx)
    sliced._minibatch_step(mb, parts)
    masked._graph_step(mb, tuple(st for st, _, _ in parts))
    torch.testing.assert_close(masked._loss_sum, sliced._loss_sum, rtol=1e-4, atol=1e-5)
    assert_same_networks(sliced, masked, rtol=1e-4, atol=1e-5)  # float32 sums in another order, then Adam
  assert sliced._loss_sum.abs().sum() > 0
