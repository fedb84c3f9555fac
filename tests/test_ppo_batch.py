"""BodyGen's PPO batch and loss against values worked from their formulas [12.3-12.5]: value targets of truncated
episodes, what the return trackers and the observation normaliser fold in, per-kind standardisation, the design
states' critic, the clipped surrogate and the passes' shuffles."""

import copy
import dataclasses
import math

import pytest
import torch

from gecode_warp.config import PPOConfig
from gecode_warp.env import STAGE_CONTROL, CoDesignEnv
from gecode_warp.ppo.bodygen import BodyGenPPO, _standardise
from gecode_warp.tasks import get_task

WORLDS, HORIZON = 4, 10


def fork(ppo: BodyGenPPO) -> BodyGenPPO:
  """A deep copy of a learner (networks, optimisers, normalisers, storage) on the same env."""
  return copy.deepcopy(ppo, {id(ppo.env): ppo.env})


@pytest.fixture(scope="module")
def rollout():
  """A Cheetah learner after one 10-step rollout of 4 worlds whose episodes are truncated after 2 control steps: an
  8-step episode per world (6 design + 2 control steps), so a truncated row and 6 ready design states, then the next
  episode's first 2 design states, which wait in the design buffer. Tests fork it rather than change it."""
  env = CoDesignEnv(dataclasses.replace(get_task("cheetah"), max_control_steps=2), WORLDS, seed=0)
  env.reset()
  torch.manual_seed(0)
  ppo = BodyGenPPO(env, PPOConfig(batch=WORLDS * HORIZON, minibatch=32, passes=2))
  ppo.collect()
  return ppo


@pytest.fixture(scope="module")
def built(rollout):
  """(a fork of `rollout` after `build_batch`, its batch, the design buffer's ready mask before it)."""
  ppo = fork(rollout)
  ready = ppo.design.ready.clone()
  return ppo, ppo.build_batch(), ready


def kinds(batch):
  """(valid control states, valid design states) of a batch, [M] bool each."""
  control = batch.valid & (batch.stage == STAGE_CONTROL)
  return control, batch.valid & (batch.stage != STAGE_CONTROL)


def test_truncated_rows_bootstrap_on_their_final_observation(rollout, built):
  """A row that ends its episode by truncation has the value target r + gamma V(final observation) (GAE's delta,
  the recursion cut there): V from the control critic on the rows as the updated normaliser reads them, in return
  units of the tracker before the batch (its prior, std 1)."""
  ppo, batch, _ = built
  s = ppo.store
  truncated = s["done"] & ~s["terminated"]
  assert truncated.sum() == WORLDS
  with torch.no_grad():
    rows = ppo.obs_norm(s["final_rows"][truncated])
    v_final = ppo.critic.stage_value(STAGE_CONTROL, rows, s["final_index"][truncated], s["final_valid"][truncated])
  v_final = v_final * rollout.control_scale.std.float()
  expected = s["reward"][truncated] + ppo.cfg.gamma * v_final
  target = batch.target[: HORIZON * WORLDS].view(HORIZON, WORLDS)[truncated]  # scaled by the updated tracker
  torch.testing.assert_close(target * ppo.control_scale.std.float(), expected, rtol=1e-5, atol=1e-5)


def test_standardise_over_the_valid_entries_only():
  """Valid 1, 2, 3: mean 2, (unbiased) std 1; the invalid 100 is left as it is."""
  out = _standardise(torch.tensor([1.0, 2.0, 3.0, 100.0]), torch.tensor([True, True, True, False]))
  torch.testing.assert_close(out, torch.tensor([-1.0, 0.0, 1.0, 100.0]))


def test_batch_advantages_are_standardised_per_kind(built):
  """Control (GAE) and design (Monte-Carlo) advantages each have mean 0 and std 1 over their valid states."""
  _, batch, _ = built
  for kind in kinds(batch):
    a = batch.advantage[kind].double()
    assert kind.sum() >= 2 * WORLDS
    assert a.mean().abs() < 1e-5 and (a.std() - 1.0).abs() < 1e-5


def test_trackers_and_normaliser_fold_in_the_batchs_valid_states_only(rollout, built):
  """The design return tracker takes one sample per ready design state, the control one per control state (both on
  top of their prior of one); the observation normaliser takes every valid row of those states, not the rows of
  design slots that are not ready (a running episode's, or ones handed out before)."""
  ppo, batch, ready = built
  control, design = kinds(batch)
  assert design.sum() == ready.sum() > 0
  assert ppo.design_scale.count.item() == rollout.design_scale.count.item() + ready.sum().item()
  assert ppo.control_scale.count.item() == rollout.control_scale.count.item() + control.sum().item()
  assert rollout.obs_norm.count.item() == 0
  assert ppo.obs_norm.count.item() == (batch.valid_rows & batch.valid[:, None]).sum().item()
  unready_design = torch.arange(batch.valid.shape[0]) >= HORIZON * WORLDS
  assert (batch.valid_rows & (unready_design & ~batch.valid)[:, None]).any()  # rows it must leave out


def test_design_advantages_come_from_the_design_critics(rollout, built):
  """Scaling the control critic's output layer changes the control advantages and leaves the design ones: design
  states are valued by their own stage's network."""
  _, batch, _ = built
  ppo = fork(rollout)
  with torch.no_grad():
    ppo.critic.heads[STAGE_CONTROL][-1].weight.mul_(3.0)
  changed = ppo.build_batch()
  control, design = kinds(batch)
  torch.testing.assert_close(changed.advantage[design], batch.advantage[design], rtol=1e-6, atol=1e-6)
  assert (changed.advantage[control] - batch.advantage[control]).abs().max() > 1e-2


def test_surrogate_is_the_pessimistic_clipped_term(built):
  """One minibatch of the whole batch, one pass, every ratio 0.5 (old log-probabilities raised by log 2), advantage
  +1 for half the states and -1 for the others: -min(r A, clip(r, 0.8, 1.2) A) is -min(0.5, 0.8) = -0.5 and
  -min(-0.5, -0.8) = 0.8, so the policy loss is (-0.5 + 0.8) / 2 = 0.15, and every ratio is clipped."""
  ppo, batch, _ = built
  ppo = fork(ppo)
  n = int(batch.valid.sum())
  assert n % 2 == 0
  ppo.cfg = dataclasses.replace(ppo.cfg, minibatch=n, passes=1)
  advantage = torch.where(batch.valid.cumsum(0) <= n // 2, 1.0, -1.0)
  shifted = dataclasses.replace(batch, log_prob=batch.log_prob + math.log(2.0), advantage=advantage)
  out = ppo.update(shifted)
  assert out["policy_loss"].item() == pytest.approx(0.15, abs=1e-5)
  assert out["clip_fraction"].item() == 1.0


def test_every_pass_reshuffles_the_stage_ordered_batch(built):
  """Each pass's order is a permutation of the batch sorted by stage (invalid states last), and the two passes'
  orders differ: each shuffles anew."""
  ppo, batch, _ = built
  torch.manual_seed(1)
  key, orders = ppo.stage_orders(batch)
  assert len(orders) == 2
  for order in orders:
    assert torch.equal(order.sort().values, torch.arange(key.shape[0]))
    assert (key[order].diff() >= 0).all()
  assert not torch.equal(orders[0], orders[1])
