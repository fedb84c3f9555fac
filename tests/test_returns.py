"""Credit assignment against hand-worked sequences [12.4]."""

import copy

import pytest
import torch

from gecode_warp.config import PPOConfig
from gecode_warp.env import STAGE_ATTRIBUTE, STAGE_CONTROL, STAGE_TOPOLOGY, CoDesignEnv, EnvActions
from gecode_warp.ppo import bodygen
from gecode_warp.ppo.bodygen import BodyGenPPO
from gecode_warp.ppo.returns import DesignReturns, control_gae


def test_gae_bootstraps_truncation_not_termination():
  g, lam = 0.9, 0.5
  # one world: control steps t=0,1 then terminated at t=1; t=2 control, truncated at t=2
  reward = torch.tensor([[1.0], [2.0], [3.0]])
  value = torch.tensor([[0.5], [0.25], [1.0]])
  # V(s1); V(final) of the terminated, never read (NaN after a non-finite state); V(final) of the truncated
  next_value = torch.tensor([[0.25], [float("nan")], [4.0]])
  terminated = torch.tensor([[False], [True], [False]])
  done = torch.tensor([[False], [True], [True]])
  adv, target = control_gae(reward, value, next_value, terminated, done, g, lam)
  d2 = 3.0 + g * 4.0 - 1.0  # truncation bootstraps
  d1 = 2.0 - 0.25  # termination does not
  d0 = 1.0 + g * 0.25 - 0.5
  expected = torch.tensor([[d0 + g * lam * d1], [d1], [d2]])
  torch.testing.assert_close(adv, expected)
  torch.testing.assert_close(target, value + expected)


def test_a_truncated_row_cuts_the_recursion_it_bootstraps():
  """Row 0 is truncated (done, not terminated): it bootstraps on V' of its final observation, and row 1 belongs to
  the next episode, so its advantage does not flow back. delta = (1 + 0.9 * 5, 1 + 0.9 * 0) = (5.5, 1):
  A_1 = 1, A_0 = delta_0 = 5.5 (carrying A_1 over the episode end would give 5.5 + 0.9 * 0.5 * 1 = 5.95)."""
  reward = torch.ones(2, 1)
  value = torch.zeros(2, 1)
  next_value = torch.tensor([[5.0], [0.0]])
  terminated = torch.zeros(2, 1, dtype=torch.bool)
  done = torch.tensor([[True], [False]])
  adv, target = control_gae(reward, value, next_value, terminated, done, 0.9, 0.5)
  torch.testing.assert_close(adv, torch.tensor([[5.5], [1.0]]))
  torch.testing.assert_close(target, torch.tensor([[5.5], [1.0]]))  # V + A with V = 0


def test_a_done_row_cuts_even_a_non_finite_next_advantage():
  """The row after a done one may be valued as the finished episode's last state (`build_batch` does so for the
  design row that follows), NaN after a non-finite state: that row's advantage is NaN, and the done row's stays
  its own delta (a product with not_done would give 0 * NaN = NaN)."""
  reward = torch.ones(2, 1)
  value = torch.tensor([[0.0], [float("nan")]])
  next_value = torch.tensor([[float("nan")], [0.0]])
  terminated = torch.tensor([[True], [False]])
  adv, _ = control_gae(reward, value, next_value, terminated, terminated, 0.9, 0.5)
  assert adv[0, 0].item() == 1.0 and adv[1, 0].isnan()


def test_gae_crosses_the_rollout_boundary_with_the_next_value():
  reward = torch.ones(2, 1)
  value = torch.zeros(2, 1)
  next_value = torch.tensor([[0.0], [10.0]])  # the last row bootstraps on the state after the horizon
  never = torch.zeros(2, 1, dtype=torch.bool)
  adv, _ = control_gae(reward, value, next_value, never, never, 0.5, 1.0)
  torch.testing.assert_close(adv, torch.tensor([[1.0 + 0.5 * 6.0], [6.0]]))


def test_design_states_wait_for_their_episode_return():
  buf = DesignReturns(2, 6, {"x": ((), torch.float32)}, "cpu", episodes=1)
  both = torch.ones(2, dtype=torch.bool)
  for step in range(6):  # world 0 and 1 run their design stages together
    buf.record(torch.full((2,), step), both, {"x": torch.tensor([float(step), 10.0 + step])})
  data, target, valid = buf.take_ready()
  assert not valid.any()  # no episode has ended: nothing to train yet
  buf.finish(torch.tensor([False, True]), torch.tensor([0.0, 42.0]))  # world 1 ended, in a later rollout
  data, target, valid = buf.take_ready()
  assert valid.tolist() == [False] * 6 + [True] * 6
  assert target[valid].tolist() == [42.0] * 6
  assert data["x"][valid].tolist() == [10.0, 11.0, 12.0, 13.0, 14.0, 15.0]
  assert not buf.take_ready()[2].any()  # handed out once
  buf.finish(torch.tensor([True, False]), torch.tensor([-3.0, 0.0]))
  _, target, valid = buf.take_ready()
  assert valid.tolist() == [True] * 6 + [False] * 6 and target[:6].tolist() == [-3.0] * 6


def test_two_short_episodes_of_one_world_in_one_rollout_are_both_kept():
  buf = DesignReturns(1, 2, {"x": ((), torch.float32)}, "cpu", episodes=3)
  one = torch.ones(1, dtype=torch.bool)
  for episode, ret in ((0, 5.0), (1, 7.0)):
    for step in range(2):
      buf.record(torch.tensor([step]), one, {"x": torch.tensor([10.0 * episode + step])})
    buf.finish(one, torch.tensor([ret]))
  buf.record(torch.tensor([0]), one, {"x": torch.tensor([99.0])})  # a third episode starts, not finished
  data, target, valid = buf.take_ready()
  assert sorted(zip(data["x"][valid].tolist(), target[valid].tolist(), strict=True)) == [
    (0.0, 5.0),
    (1.0, 5.0),
    (10.0, 7.0),
    (11.0, 7.0),
  ]


def test_only_the_steps_an_episode_recorded_become_ready():
  """An episode the buffer saw only part of (it began before the learner, say) hands out only the steps it recorded,
  one it saw none of hands out nothing, and a slot used again forgets what its earlier episode recorded. One world,
  2 slots of 3 steps: episode A records steps 0-2 (slot 0); B records nothing (slot 1); C only step 2 (slot 0)."""
  buf = DesignReturns(1, 3, {"x": ((), torch.float32)}, "cpu", episodes=2)
  one = torch.ones(1, dtype=torch.bool)
  for step in range(3):
    buf.record(torch.tensor([step]), one, {"x": torch.tensor([float(step)])})
  buf.finish(one, torch.tensor([1.0]))
  assert buf.take_ready()[2].tolist() == [True] * 3 + [False] * 3
  buf.finish(one, torch.tensor([2.0]))  # B: no step recorded
  assert not buf.take_ready()[2].any()
  buf.record(torch.tensor([2]), one, {"x": torch.tensor([30.0])})
  buf.finish(one, torch.tensor([3.0]))  # C
  data, target, valid = buf.take_ready()
  assert valid.tolist() == [False, False, True] + [False] * 3
  assert data["x"][valid].tolist() == [30.0] and target[valid].tolist() == [3.0]


def test_design_values_run_each_stage_network_on_its_own_slots():
  """`build_batch` values the design buffer by fixed slices (each episode slot's topology steps, then its attribute
  step): the stages recorded there are those of the slices, and the values equal the per-state critic (every stage
  network on every state, each taking its own stage's) in the design tracker's units."""
  env = CoDesignEnv("cheetah", 6)
  ppo = BodyGenPPO(env, PPOConfig(batch=60, minibatch=32, passes=1))
  env.reset()
  ppo.collect()
  ppo.design_scale.var.fill_(9.0)  # std 3
  recorded = ppo.design.filled | ppo.design.ready  # [N, E, S]
  assert recorded.any()
  slices = torch.tensor([STAGE_TOPOLOGY] * env.spec.num_topology_steps + [STAGE_ATTRIBUTE]).expand_as(recorded)
  assert torch.equal(ppo.design.data["stage"][recorded], slices[recorded])
  ready = {k: v.flatten(0, 2) for k, v in ppo.design.data.items()}
  keys = ("rows", "index", "valid_rows", "gene")
  got = ppo._per_design_stage(lambda st, x: ppo._values(*(x[k] for k in keys[:3]), st, x["gene"]), ready, keys)
  with torch.no_grad():
    rows = ppo.obs_norm(ready["rows"])
    per_state = ppo.critic(rows, ready["index"], ready["valid_rows"], slices.flatten(), ppo._g(ready["gene"]))
  torch.testing.assert_close(got, ppo.design_scale.unscale(per_state), rtol=1e-6, atol=1e-6)
  assert got.shape == (recorded.numel(),) and got.abs().sum() > 0


@pytest.mark.parametrize("algo", ["bodygen", "gecode"])
def test_one_control_pass_gives_gae_the_two_pass_values(algo, cheetah_env, learner, monkeypatch):
  """`build_batch`'s single control-critic pass (each finished episode's last state in place of its successor) hands
  GAE, on every control row, V(s_t) and V' = V(final observation, under the finished episode's gene) where the
  episode ended at t, else V(s_t+1). The second 8-step rollout of 11-step episodes starts in control (rows 0-2),
  truncates at row 2, then designs; under GeCode some world's next episode draws another gene."""
  env = cheetah_env(3, control_steps=5)
  torch.manual_seed(0)
  ppo = learner(algo, env, PPOConfig(batch=24, minibatch=8, passes=1))
  ppo.collect()
  ppo.build_batch()
  ppo.collect()
  s, H = ppo.store, ppo.horizon
  control = s["stage"][:H] == STAGE_CONTROL
  assert control[0].all() and s["done"][2].all() and not control[3:].any()
  if algo == "gecode":
    assert not torch.equal(s["gene"][2], s["gene"][3])
  scale = copy.deepcopy(ppo.control_scale)  # build_batch values before it updates the tracker
  seen = {}

  def spy(reward, value, next_value, *args):
    seen.update(value=value, next_value=next_value)
    return control_gae(reward, value, next_value, *args)

  monkeypatch.setattr(bodygen, "control_gae", spy)
  ppo.build_batch()

  def values(rows, index, valid, gene):  # [H, n] control-critic values in return units, rows as build_batch read them
    args = (ppo.obs_norm(rows.flatten(0, 1)), index.flatten(0, 1), valid.flatten(0, 1), ppo._g(gene.flatten(0, 1)))
    with torch.no_grad():
      return scale.unscale(ppo.critic.stage_value(STAGE_CONTROL, *args)).view(H, -1)

  now = values(s["rows"][:H], s["index"][:H], s["valid_rows"][:H], s["gene"][:H])
  after = values(s["rows"][1:], s["index"][1:], s["valid_rows"][1:], s["gene"][1:])
  final = values(s["final_rows"], s["final_index"], s["final_valid"], s["gene"][:H])
  torch.testing.assert_close(seen["value"][control], now[control])
  torch.testing.assert_close(seen["next_value"][control], torch.where(s["done"], final, after)[control])
  assert not torch.equal(final[2], after[2])  # the truncated row's V' is not its successor's


def test_control_gae_never_reads_design_state_values():
  """On a real rollout (episodes ending and new design episodes starting), the control rows' advantages and targets
  do not change when every design state's value is replaced by garbage: the control critic alone can value the
  rollout (`build_batch`)."""
  env = CoDesignEnv("cheetah", 6, seed=0)
  ppo = BodyGenPPO(env, PPOConfig(batch=6 * 40, minibatch=32, passes=1))
  env.reset()
  ppo.collect()
  s = ppo.store
  H = ppo.horizon
  control = s["stage"] == STAGE_CONTROL  # [H + 1, N]
  assert (control[:-1] & ~control[1:]).any() and (~control).any()  # control -> design transitions happen
  assert not (control[:-1] & ~control[1:] & ~s["done"]).any()  # and only where the episode ended
  g = torch.Generator().manual_seed(0)
  values = torch.randn(H + 1, *control.shape[1:], generator=g)
  at_final = torch.randn(H, *control.shape[1:], generator=g)
  garbage = torch.where(control, values, 1e6 * torch.randn(values.shape, generator=g))
  outputs = []
  for v in (values, garbage):
    next_value = torch.where(s["done"], at_final, v[1:])
    outputs.append(control_gae(s["reward"], v[:H], next_value, s["terminated"], s["done"], 0.995, 0.95))
  rows = control[:H]
  for clean, dirty in zip(*outputs, strict=True):
    torch.testing.assert_close(dirty[rows], clean[rows], rtol=0, atol=1e-4)


def test_a_non_finite_physics_state_leaves_the_batch_finite():
  """Mid-rollout, every control world's state turns NaN: the env ends those episodes (reward 0, counted as
  non-finite), their NaN final observations are never bootstrapped, and the batch and the update stay finite."""
  env = CoDesignEnv("cheetah", 4, seed=5)
  ppo = BodyGenPPO(env, PPOConfig(batch=40, minibatch=8, passes=1))
  env.reset()
  step, calls = env.step, []

  def poisoned(actions):
    calls.append(None)
    if len(calls) == 8:  # worlds are in their control stage from step 7
      env.qvel.copy_(torch.where((env.stage == STAGE_CONTROL)[:, None], float("nan"), env.qvel))
    return step(actions)

  env.step = poisoned
  stats = ppo.collect()
  assert stats["non_finite_episodes"].item() == 4 and stats["episodes"].item() == 4
  assert not torch.isfinite(ppo.store["final_rows"]).all()  # the NaN final observations are in the store
  batch = ppo.build_batch()
  assert torch.isfinite(batch.advantage[batch.valid]).all() and torch.isfinite(batch.target[batch.valid]).all()
  assert torch.isfinite(ppo.control_scale.std) and torch.isfinite(ppo.obs_norm.mean).all()
  losses = ppo.update(batch)
  assert all(torch.isfinite(v) for v in losses.values())
  assert all(torch.isfinite(p).all() for p in ppo.policy.parameters())


def test_old_log_probs_are_the_policy_as_the_update_starts():
  """Every batch's old log-probabilities are its actions' under the current policy and the just-updated normaliser
  (each PPO ratio starts at 1), also for design states sampled epochs before their episode ended."""
  env = CoDesignEnv("cheetah", 4, seed=2)
  ppo = BodyGenPPO(env, PPOConfig(batch=24, minibatch=8, passes=1))
  env.reset()
  designs = 0
  for _ in range(6):
    ppo.collect()
    b = ppo.build_batch()
    v = b.valid
    actions = EnvActions(b.topology[v], b.attributes[v], b.control[v])
    with torch.no_grad():
      expected = ppo.policy.log_prob(ppo.obs_norm(b.rows[v]), b.index[v], b.valid_rows[v], b.stage[v], actions)
    torch.testing.assert_close(b.log_prob[v], expected, rtol=1e-5, atol=1e-4)
    designs += int((b.stage[v] < 2).sum())
    ppo.update(b)
  assert designs > 0  # design states were among them


ONE = torch.ones(1, dtype=torch.bool)


def test_a_slot_rewritten_by_the_next_episode_is_not_ready():
  """Spec 12.4.5: a design state trains on the Monte-Carlo return of *its own* episode. With one episode slot, the
  next episode's first transition overwrites step 0 of a finished (ready, not yet handed out) episode: that
  transition now belongs to a running episode and must not train on the finished one's return 5; step 1 (value 11)
  still does."""
  buf = DesignReturns(1, 2, {"x": ((), torch.float32)}, "cpu", episodes=1)
  for step in range(2):
    buf.record(torch.tensor([step]), ONE, {"x": torch.tensor([10.0 + step])})
  buf.finish(ONE, torch.tensor([5.0]))
  buf.record(torch.tensor([0]), ONE, {"x": torch.tensor([99.0])})  # the next episode starts in the same slot
  data, target, valid = buf.take_ready()
  assert valid.tolist() == [False, True]
  assert data["x"][valid].tolist() == [11.0] and target[valid].tolist() == [5.0]


def test_a_later_episode_of_the_slot_keeps_the_earlier_ready_targets():
  """Each design state keeps the return of *its own* episode. One slot of 2 steps: A records steps 0, 1 (10, 11) and
  ends with return 5; before the hand-out B rewrites step 0 (99) and ends with return 7. Step 0 trains on 7 and
  step 1, still A's, on 5 (not on B's 7)."""
  buf = DesignReturns(1, 2, {"x": ((), torch.float32)}, "cpu", episodes=1)
  for step in range(2):
    buf.record(torch.tensor([step]), ONE, {"x": torch.tensor([10.0 + step])})
  buf.finish(ONE, torch.tensor([5.0]))
  buf.record(torch.tensor([0]), ONE, {"x": torch.tensor([99.0])})
  buf.finish(ONE, torch.tensor([7.0]))
  data, target, valid = buf.take_ready()
  assert valid.tolist() == [True, True]
  assert data["x"].tolist() == [99.0, 11.0] and target.tolist() == [7.0, 5.0]


def test_episode_slots_are_reused_round_robin():
  """DesignReturns keeps up to `episodes` finished episodes of a world until they are handed out (spec 12.4.5: every
  finished episode's design states train). Two slots: episodes A, B finish, are taken; then C and D both finish
  before the next take, and both must be handed out (returns 3 and 4), not D over C."""
  buf = DesignReturns(1, 1, {"x": ((), torch.float32)}, "cpu", episodes=2)
  step = torch.tensor([0])
  for ret in (1.0, 2.0):
    buf.record(step, ONE, {"x": torch.tensor([ret])})
    buf.finish(ONE, torch.tensor([ret]))
  _, target, valid = buf.take_ready()
  assert sorted(target[valid].tolist()) == [1.0, 2.0]
  for ret in (3.0, 4.0):
    buf.record(step, ONE, {"x": torch.tensor([ret])})
    buf.finish(ONE, torch.tensor([ret]))
  data, target, valid = buf.take_ready()
  assert sorted(target[valid].tolist()) == [3.0, 4.0] and sorted(data["x"][valid].tolist()) == [3.0, 4.0]


def test_a_finished_episode_waits_while_the_next_one_designs(cheetah_env):
  """Spec 12.4.5 (design targets are the episode's Monte-Carlo return): a finished episode's 6 design states wait
  on the device until the update hands them out, while the world's next episode already designs. Cheetah with one
  control step (episodes of 6 design + 1 control transitions), a horizon of 4: rollout 1 records design steps 0-3;
  rollout 2 steps 4, 5, the control step that ends the episode, and the next episode's step 0 -- all 6 of the
  finished episode are then ready, none overwritten."""
  env = cheetah_env(1, control_steps=1)
  torch.manual_seed(0)
  ppo = BodyGenPPO(env, PPOConfig(batch=4, minibatch=2, passes=1))
  ppo.collect()
  assert not ppo.design.ready.any()
  ppo.collect()
  assert ppo.store["done"][:, 0].tolist() == [False, False, True, False]
  _, target, valid = ppo.design.take_ready()
  assert valid.sum().item() == 6
