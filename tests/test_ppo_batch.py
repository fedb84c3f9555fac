"""BodyGen's PPO batch and loss against values worked from their formulas [12.3-12.5]: value targets of truncated
episodes, what the return trackers and the observation normaliser fold in, per-kind standardisation, the design
states' critic, the clipped surrogate and the passes' shuffles."""

import copy
import dataclasses
import math

import pytest
import torch
from torch import nn

from gecode_warp.config import PPOConfig
from gecode_warp.env import STAGE_ATTRIBUTE, STAGE_CONTROL, STAGE_TOPOLOGY
from gecode_warp.ppo import bodygen
from gecode_warp.ppo.bodygen import BodyGenPPO, _standardise, _step

WORLDS, HORIZON = 4, 10


def fork(ppo: BodyGenPPO) -> BodyGenPPO:
  """A deep copy of a learner (networks, optimisers, normalisers, storage) on the same env."""
  return copy.deepcopy(ppo, {id(ppo.env): ppo.env})


@pytest.fixture(scope="module")
def rollout(cheetah_env):
  """A Cheetah learner after one 10-step rollout of 4 worlds whose episodes are truncated after 2 control steps: an
  8-step episode per world (6 design + 2 control steps), so a truncated row and 6 ready design states, then the next
  episode's first 2 design states, which wait in the design buffer. Tests fork it rather than change it."""
  env = cheetah_env(WORLDS)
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


def test_the_state_after_an_episode_end_is_a_design_state(rollout):
  """`build_batch` values a finished episode's last state in place of its successor, which must be the next
  episode's first state, a design state, whose control value GAE does not read."""
  s = rollout.store
  H = rollout.horizon
  assert s["done"].any()
  assert (s["stage"][1 : H + 1][s["done"]] != STAGE_CONTROL).all()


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


def test_design_advantages_are_the_return_less_their_own_stage_critics_value(rollout, monkeypatch):
  """Before standardisation, a ready design state's advantage is its episode's return less the value of its own
  stage's critic (the topology network on topology steps, the attribute network on the attribute step), in the
  design tracker's units as build_batch starts."""
  ppo = fork(rollout)
  scale = copy.deepcopy(ppo.design_scale)
  data = {k: v.flatten(0, 2).clone() for k, v in ppo.design.data.items()}
  ready, target = ppo.design.ready.flatten().clone(), ppo.design.target.flatten().clone()
  assert set(data["stage"][ready].tolist()) == {STAGE_TOPOLOGY, STAGE_ATTRIBUTE}
  seen = []

  def spy(x, valid):
    seen.append(x)
    return _standardise(x, valid)

  monkeypatch.setattr(bodygen, "_standardise", spy)
  ppo.build_batch()
  with torch.no_grad():
    value = ppo.critic(ppo.obs_norm(data["rows"]), data["index"], data["valid_rows"], data["stage"])
  torch.testing.assert_close(seen[1][ready], (target - scale.unscale(value))[ready])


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


def test_gradients_are_norm_clipped_before_the_step():
  """Spec 12.1: gradient clipping to a global norm (40), applied to each optimiser's parameters. A gradient (30, 40)
  of norm 50 is scaled to norm 40, (24, 32); with plain SGD of lr 1 from 0 the weight becomes -(24, 32)."""
  lin = nn.Linear(2, 1, bias=False)
  with torch.no_grad():
    lin.weight.zero_()
  optimiser = torch.optim.SGD(lin.parameters(), lr=1.0)
  loss = lin(torch.tensor([[30.0, 40.0]])).sum()
  _step(optimiser, loss, 40.0, [])
  torch.testing.assert_close(lin.weight.detach(), torch.tensor([[-24.0, -32.0]]))


def test_the_horizon_rounds_up_so_an_epoch_has_at_least_a_batch(cheetah_env):
  """Spec 12.1: a batch per epoch is >= 50 000 transitions; PPOConfig: horizon = ceil(batch / num_worlds). A batch of
  10 over 4 worlds needs a horizon of 3 (12 transitions), not 2 (8 < 10)."""
  env = cheetah_env(4)
  ppo = BodyGenPPO(env, PPOConfig(batch=10, minibatch=2, passes=1))
  assert ppo.horizon == 3 and ppo.horizon * env.num_worlds >= 10


def test_rollouts_act_on_normalised_rows(cheetah_env):
  """Spec 12.3: the observation normaliser is frozen during sampling, and the policy reads normalised rows [12.2].
  With a normaliser of mean 1 and std 2, the rollout's actions and log-probabilities are the policy's on
  (x - 1) / 2."""
  env = cheetah_env(2)
  torch.manual_seed(0)
  ppo = BodyGenPPO(env, PPOConfig(batch=4, minibatch=2, passes=1))
  ppo.obs_norm.mean.fill_(1.0)
  ppo.obs_norm.var.fill_(4.0)
  ppo.obs_norm.count.fill_(10.0)
  obs = env.obs
  _, log_prob = ppo.act(obs, deterministic=True)
  with torch.no_grad():
    rows = ((obs.limb_obs - 1.0) / (2.0 + 1e-8)).clamp(-10, 10)
    _, expected = ppo.policy.sample_all_stages(rows, obs.limb_index, obs.limb_valid, obs.stage, True)
  torch.testing.assert_close(log_prob, expected)


def test_logged_limbs_are_those_of_the_finished_episodes_designs(cheetah_env):
  """EPISODE_STATS: limb_sum sums the limb counts of the episodes that ended in the rollout (the design each one
  committed and ran, spec 12.7 logging), not of the initial design the world was reset to. Cheetah with one
  control step: every world's episode ends at t = 6, the designs then hold the limbs of the final observation."""
  env = cheetah_env(4, control_steps=1)
  torch.manual_seed(0)
  ppo = BodyGenPPO(env, PPOConfig(batch=28, minibatch=4, passes=1))
  stats = ppo.collect()
  s = ppo.store
  assert s["done"][6].all() and stats["episodes"].item() == 4
  final = s["final_valid"][6].sum(1)
  assert final.sum().item() != env.obs.limb_valid.sum().item()  # the designs grew or shrank: the two counts differ
  assert stats["limb_sum"].item() == final.sum().item()


@pytest.fixture(scope="module")
def cheetah_rollout(cheetah_env):
  """A Cheetah learner (2 worlds, horizon 7) after one rollout: each world's 6 design steps and first control step,
  so 2 valid control states and no ready design state. Tests fork it."""
  env = cheetah_env(2)
  torch.manual_seed(0)
  ppo = BodyGenPPO(env, PPOConfig(batch=14, minibatch=1, passes=2, cuda_graphs=False))
  ppo.collect()
  return ppo


def test_update_losses_are_means_over_every_minibatch_step_of_every_pass(cheetah_rollout):
  """BodyGenPPO.update returns the mean losses of its steps: 2 passes x floor(M_valid / minibatch) critic steps; the
  reported value loss is their average."""
  ppo = fork(cheetah_rollout)
  batch = ppo.build_batch()
  losses = []
  step = ppo._critic_step

  def spy(*args):
    loss = step(*args)
    losses.append(loss.item())
    return loss

  ppo._critic_step = spy
  out = ppo.update(batch)
  assert len(losses) == 2 * int(batch.valid.sum()) == 4
  assert out["value_loss"].item() == pytest.approx(sum(losses) / len(losses), rel=1e-5)


def test_the_ratio_is_clipped_symmetrically_above_one(cheetah_rollout):
  """Spec 12.5: surrogate -E[min(rho A, clip(rho, 0.8, 1.2) A)]. One minibatch of both control states, every ratio 2
  (old log-probabilities lowered by log 2), advantages +1 and -1: -min(2, 1.2) = -1.2 and -min(-2, -1.2) = 2, so the
  policy loss is (-1.2 + 2) / 2 = 0.4 (an upper clip at 1.4 would give 0.3)."""
  ppo = fork(cheetah_rollout)
  batch = ppo.build_batch()
  assert int(batch.valid.sum()) == 2
  ppo.cfg = dataclasses.replace(ppo.cfg, minibatch=2, passes=1)
  advantage = torch.where(batch.valid.cumsum(0) <= 1, 1.0, -1.0)
  shifted = dataclasses.replace(batch, log_prob=batch.log_prob - math.log(2.0), advantage=advantage)
  out = ppo.update(shifted)
  assert out["policy_loss"].item() == pytest.approx(0.4, abs=1e-5)
  assert out["clip_fraction"].item() == 1.0


def test_the_critic_loss_is_the_mse_to_the_scaled_targets(cheetah_rollout):
  """Spec 12.4.6: the critic loss is the MSE between the critic output and the scaled targets. One pass, one
  minibatch of both control states: the reported value loss is mean((V - target)^2) with V the control critic's
  output before its step."""
  ppo = fork(cheetah_rollout)
  batch = ppo.build_batch()
  ppo.cfg = dataclasses.replace(ppo.cfg, minibatch=2, passes=1)
  v = batch.valid
  with torch.no_grad():
    pred = ppo.critic.stage_value(STAGE_CONTROL, ppo.obs_norm(batch.rows[v]), batch.index[v], batch.valid_rows[v])
  expected = (pred - batch.target[v]).pow(2).mean().item()
  assert abs(expected - (pred - batch.target[v]).abs().mean().item()) > 1e-3  # the two losses differ here
  assert ppo.update(batch)["value_loss"].item() == pytest.approx(expected, rel=1e-5)


def test_the_control_tracker_folds_in_the_control_value_targets(cheetah_rollout):
  """Spec 12.4.6: update the return trackers with their targets. The rollout's only control states are each world's
  first control step t = 6, whose episode runs on past the horizon: target G = V_6 + A_6 = r_6 + gamma V(s_7). The
  control tracker (prior: one observation, mean 0, variance 1) pooled with these 2 targets has mean sum(G) / 3 and
  variance (1 + 2 var(G) + (2 / 3) mean(G)^2) / 3."""
  ppo = fork(cheetah_rollout)
  ppo.build_batch()
  s = ppo.store
  assert (s["stage"][6] == STAGE_CONTROL).all() and not s["done"][6].any()
  with torch.no_grad():
    v_next = ppo.critic.stage_value(STAGE_CONTROL, ppo.obs_norm(s["rows"][7]), s["index"][7], s["valid_rows"][7])
  g = (s["reward"][6] + ppo.cfg.gamma * v_next).double()
  m, v = g.mean(), g.var(unbiased=False)
  assert ppo.control_scale.count.item() == 3.0
  torch.testing.assert_close(ppo.control_scale.mean, g.sum() / 3, rtol=1e-4, atol=1e-5)
  torch.testing.assert_close(ppo.control_scale.var, (1 + 2 * v + 2 / 3 * m**2) / 3, rtol=1e-4, atol=1e-5)
