"""MoSAT stack and BodyGen networks [12.2]: shapes, padding, equivariance, log-probabilities, sampling, sizes."""

import functools
import math

import pytest
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from gecode_warp import get_task
from gecode_warp.env import STAGE_CONTROL, EnvActions
from gecode_warp.policies import BodyGenCritic, BodyGenPolicy, GeneConditioning, LimbTransformer
from gecode_warp.policies.transformer import _Block

CRAWLER = get_task("crawler")
B, L = 6, 7


def batch(d=CRAWLER.obs_dim, b=B, n=L, seed=0):
  """Random float64 rows, path indices (0 on padding), validity (root always valid) and stages 0, 1, 2, 0, ..."""
  g = torch.Generator().manual_seed(seed)
  counts = torch.randint(1, n + 1, (b,), generator=g)
  counts[0] = n
  valid = torch.arange(n) < counts[:, None]
  obs = torch.randn(b, n, d, generator=g, dtype=torch.float64)
  index = torch.randint(1, 256, (b, n), generator=g)
  index[:, 0] = 0
  return obs, torch.where(valid, index, 0), valid, torch.arange(b) % 3


def perturb_padding(obs, index, valid, seed=1):
  g = torch.Generator().manual_seed(seed)
  pad = ~valid
  obs = torch.where(pad[..., None], 100.0 * torch.randn(obs.shape, generator=g, dtype=obs.dtype), obs)
  return obs, torch.where(pad, torch.randint(0, 256, index.shape, generator=g), index)


def permute_rows(perm, *tensors):
  return [t[:, perm] for t in tensors]


def nets(seed=0):
  torch.manual_seed(seed)
  return BodyGenPolicy(CRAWLER).double(), BodyGenCritic(CRAWLER).double()


def test_transformer_shapes_and_condition():
  obs, index, valid, _ = batch(d=9)
  net = LimbTransformer(9).double()
  out = net(obs, index, valid)
  assert out.shape == (B, L, 64) and out.dtype == torch.float64
  assert torch.all(out[~valid] == 0) and torch.all(out[valid].abs().sum(-1) > 0)
  table = torch.randn(B * L, 4, dtype=torch.float64)
  cond = lambda rows: table.view(B, L, 4) if rows is None else table[rows]  # noqa: E731
  conditioned = LimbTransformer(9, cond_dim=4).double()
  assert conditioned.input.in_features == 9 and conditioned.reproject.in_features == 64 + 4
  assert conditioned(obs, index, valid, cond).shape == (B, L, 64)
  packed = conditioned(obs, index, valid, cond, capacity=int(valid.sum()) + 3)  # the condition of the packed rows
  torch.testing.assert_close(packed, conditioned(obs, index, valid, cond))
  with pytest.raises(ValueError, match="cond_dim"):
    conditioned(obs, index, valid)
  with pytest.raises(ValueError, match="cond_dim"):
    net(obs, index, valid, cond)


def test_transformer_fully_padded_row_is_finite():
  obs, index, valid, _ = batch(d=9)
  valid[1] = False
  out = LimbTransformer(9).double()(obs, index, valid)
  assert torch.isfinite(out).all() and torch.all(out[1] == 0)


def test_padding_does_not_reach_valid_rows():
  obs, index, valid, stage = batch()
  net = LimbTransformer(CRAWLER.obs_dim).double()
  obs2, index2 = perturb_padding(obs, index, valid)
  torch.testing.assert_close(net(obs2, index2, valid)[valid], net(obs, index, valid)[valid])
  x = obs2.clone().requires_grad_()
  net(x, index2, valid).square().sum().backward()
  assert torch.all(x.grad[~valid] == 0) and torch.all(x.grad[valid].abs().sum(-1) > 0)

  policy, critic = nets()
  actions, log_prob = policy.sample(obs, index, valid, stage)
  torch.testing.assert_close(policy.log_prob(obs2, index2, valid, stage, actions), log_prob)
  torch.testing.assert_close(policy.entropy(obs2, index2, valid, stage), policy.entropy(obs, index, valid, stage))
  torch.testing.assert_close(critic(obs2, index2, valid, stage), critic(obs, index, valid, stage))
  x = obs2.clone().requires_grad_()
  (policy.log_prob(x, index2, valid, stage, actions).sum() + critic(x, index2, valid, stage).sum()).backward()
  assert torch.all(x.grad[~valid] == 0)


def test_permutation_equivariance_over_non_root_rows():
  obs, index, valid, stage = batch()
  valid[:] = True
  perm = torch.cat(
    [torch.zeros(1, dtype=torch.int64), 1 + torch.randperm(L - 1, generator=torch.Generator().manual_seed(3))]
  )
  pobs, pindex = permute_rows(perm, obs, index)
  net = LimbTransformer(CRAWLER.obs_dim).double()
  torch.testing.assert_close(net(pobs, pindex, valid), net(obs, index, valid)[:, perm])

  policy, critic = nets()
  actions, log_prob = policy.sample(obs, index, valid, stage)
  pactions = EnvActions(*permute_rows(perm, actions.topology, actions.attributes, actions.control))
  torch.testing.assert_close(policy.log_prob(pobs, pindex, valid, stage, pactions), log_prob)
  torch.testing.assert_close(critic(pobs, pindex, valid, stage), critic(obs, index, valid, stage))


def test_log_prob_and_entropy_by_hand():
  obs, index, valid, _ = batch(b=3, n=3, seed=4)
  valid = torch.tensor([[True, True, False], [True, False, False], [True, True, True]])
  stage = torch.tensor([0, 1, 2])
  policy, _ = nets()
  actions = EnvActions(
    topology=torch.tensor([[2, 1, 0], [0, 0, 0], [0, 0, 0]]),
    attributes=torch.randn(3, 3, 5, dtype=torch.float64),
    control=torch.randn(3, 3, dtype=torch.float64),
  )
  design = policy.design_rows(obs)
  logits = policy.topology_head(policy.topology(design, index, valid))[0, :2]
  attr_mean = policy.attribute_head(policy.attribute(design, index, valid))[1, :1]
  ctrl_mean = policy.control_head(policy.control(obs, index, valid))[2, :, 0]
  topo = Categorical(logits=logits)
  attr = Normal(attr_mean, policy.attribute_log_std.exp())
  ctrl = Normal(ctrl_mean, policy.control_log_std.exp())
  expected_lp = torch.stack(
    [
      topo.log_prob(actions.topology[0, :2]).sum(),
      attr.log_prob(actions.attributes[1, :1]).sum(),
      ctrl.log_prob(actions.control[2]).sum(),
    ]
  )
  expected_h = torch.stack([topo.entropy().sum(), attr.entropy().sum(), ctrl.entropy().sum()])
  torch.testing.assert_close(policy.log_prob(obs, index, valid, stage, actions), expected_lp)
  torch.testing.assert_close(policy.entropy(obs, index, valid, stage), expected_h)


def test_stage_entropy_sums_over_the_valid_limbs_only():
  """`stage_log_prob`'s entropy (the minibatch steps' entropy) of a padded batch (2 and 1 valid limbs of 3), per
  stage, against the formulas summed over the valid limbs: Gaussian 0.5 log(2 pi e sigma^2) = 0.5 log(2 pi e) +
  log sigma per dimension (5 attribute dimensions with their own log-stds, 1 control), categorical -sum p log p."""
  obs, index, _, _ = batch(b=2, n=3, seed=5)
  valid = torch.tensor([[True, True, False], [True, False, False]])
  index = torch.where(valid, index, 0)
  policy, _ = nets()
  log_std = [-1.0, -0.5, 0.0, 0.5, 1.0]
  with torch.no_grad():
    policy.attribute_log_std.copy_(torch.tensor(log_std))
    policy.control_log_std.fill_(0.3)
  limbs = torch.tensor([2.0, 1.0], dtype=torch.float64)
  half_log_2pie = 0.5 * math.log(2 * math.pi * math.e)
  attribute = limbs * sum(half_log_2pie + s for s in log_std)
  control = limbs * (half_log_2pie + 0.3)
  with torch.no_grad():
    logits = policy.topology_head(policy.topology(policy.design_rows(obs), index, valid))
  p = logits.softmax(-1)
  topology = (-(p * p.log()).sum(-1) * valid).sum(1)
  actions = (
    torch.zeros(2, 3, dtype=torch.int64),
    torch.zeros(2, 3, 5, dtype=torch.float64),
    torch.zeros(2, 3, dtype=torch.float64),
  )
  for stage, expected in enumerate((topology, attribute, control)):
    with torch.no_grad():
      _, entropy = policy.stage_log_prob(stage, obs, index, valid, actions[stage])
    torch.testing.assert_close(entropy, expected)


def test_deterministic_sampling_is_mode():
  obs, index, valid, stage = batch()
  policy, _ = nets()
  actions, log_prob = policy.sample(obs, index, valid, stage, deterministic=True)
  design = policy.design_rows(obs)
  argmax = policy.topology_head(policy.topology(design, index, valid)).argmax(-1)
  attr_mean = policy.attribute_head(policy.attribute(design, index, valid))
  ctrl_mean = policy.control_head(policy.control(obs, index, valid))[..., 0]
  for s, expected, got in (
    (0, argmax, actions.topology),
    (1, attr_mean, actions.attributes),
    (2, ctrl_mean, actions.control),
  ):
    own = (stage == s)[:, None] & valid
    torch.testing.assert_close(got[own], expected[own])
    assert torch.all(got[~own] == 0)
  torch.testing.assert_close(policy.log_prob(obs, index, valid, stage, actions), log_prob)
  assert actions.topology.dtype == torch.int64 and actions.attributes.shape == (B, L, 5) and log_prob.shape == (B,)


def test_sample_all_stages_matches_per_stage_evaluation():
  obs, index, valid, stage = batch()
  policy, _ = nets()
  batched, batched_lp = policy.sample_all_stages(obs, index, valid, stage, deterministic=True)
  per_stage, per_stage_lp = policy.sample(obs, index, valid, stage, deterministic=True)
  for name in ("topology", "attributes", "control"):
    torch.testing.assert_close(getattr(batched, name), getattr(per_stage, name))
  torch.testing.assert_close(batched_lp, per_stage_lp)
  for method in (policy.sample, policy.sample_all_stages):
    actions, log_prob = method(obs, index, valid, stage)
    torch.testing.assert_close(policy.log_prob(obs, index, valid, stage, actions), log_prob)
    for s, part in enumerate((actions.topology, actions.attributes, actions.control)):
      own = (stage == s)[:, None] & valid
      assert torch.all(part[~own] == 0)
      assert s == 0 or torch.all(part[own] != 0)


def test_topology_sampling_frequencies():
  obs, index, valid, _ = batch(b=1, seed=5)
  policy, _ = nets()
  policy.topology_head.bias.data = torch.tensor([1.0, 0.0, -1.0], dtype=torch.float64)
  k = 4000
  rep = [t.expand(k, *t.shape[1:]) for t in (obs, index, valid)]
  actions, _ = policy.sample_all_stages(*rep, torch.zeros(k, dtype=torch.int64))
  probs = policy.distribution(0, obs, index, valid).probs[0, valid[0]]
  freq = torch.nn.functional.one_hot(actions.topology[:, valid[0]], 3).double().mean(0)
  torch.testing.assert_close(freq, probs, atol=0.03, rtol=0)


def test_critic_selects_stage_network_at_root():
  obs, index, valid, stage = batch()
  _, critic = nets()
  value = critic(obs, index, valid, stage)
  assert value.shape == (B,) and value.dtype == torch.float64
  per_stage = torch.stack([critic.stage_value(s, obs, index, valid) for s in range(3)], -1)
  torch.testing.assert_close(value, per_stage[torch.arange(B), stage])
  changed = obs.clone()
  changed[:, 1:] += 1.0
  assert not torch.allclose(critic(changed, index, valid, stage), value)


def test_initialisation():
  policy = BodyGenPolicy(CRAWLER)
  assert torch.all(policy.attribute_log_std == -2.3) and torch.all(policy.control_log_std == -0.5)
  assert torch.all(policy.attribute_head.bias == 0) and torch.all(policy.control_head.bias == 0)
  assert policy.attribute_head.weight.abs().max() <= 0.1 / 8 and policy.control_head.weight.abs().max() <= 0.1 / 8
  assert BodyGenPolicy(get_task("cheetah")).control_log_std.item() == 0.0
  assert policy.topology.input.in_features == 9 and policy.control.input.in_features == 22


def count(module):
  return sum(p.numel() for p in module.parameters())


def test_parameter_counts():
  assert count(BodyGenPolicy(CRAWLER)) == pytest.approx(0.465e6, rel=0.01)
  assert count(BodyGenCritic(CRAWLER)) == pytest.approx(0.961e6, rel=0.01)


def test_gene_conditioning():
  from gecode_warp.policies import GeneConditioning
  from gecode_warp.tasks import get_task

  spec = get_task("crawler")
  policy = BodyGenPolicy(spec, GeneConditioning())
  assert abs(sum(p.numel() for p in policy.parameters()) - 0.5522e6) < 0.002e6  # the paper's GeCode policy size
  brain_only = BodyGenPolicy(spec, GeneConditioning(stages=(2,)))
  obs, index, valid, _ = batch(d=spec.obs_dim)
  gene = torch.randn(obs.shape[0], 32)
  stage = torch.full((obs.shape[0],), 2)
  a1, lp1 = policy.sample_all_stages(obs.float(), index, valid, stage, deterministic=True, gene=gene)
  a2, _ = policy.sample_all_stages(obs.float(), index, valid, stage, deterministic=True, gene=-gene)
  assert not torch.equal(a1.control, a2.control)  # the control stack reads the gene
  with pytest.raises(ValueError, match="gene-conditioned"):
    policy.sample_all_stages(obs.float(), index, valid, stage)
  topo = torch.zeros_like(stage)
  d1, _ = brain_only.sample_all_stages(obs.float(), index, valid, topo, deterministic=True, gene=gene)
  d2, _ = brain_only.sample_all_stages(obs.float(), index, valid, topo, deterministic=True, gene=-gene)
  assert torch.equal(d1.topology, d2.topology)  # no Gene2Body: design stacks ignore the gene
  critic = BodyGenCritic(spec, GeneConditioning())
  v1, v2 = critic(obs.float(), index, valid, stage, gene), critic(obs.float(), index, valid, stage, -gene)
  assert not torch.allclose(v1, v2)


def test_each_stage_is_conditioned_by_its_own_adaconcat_of_each_rows_path_index():
  """Every stack gene-conditioned: stage s's distribution is its head on its stack under the condition
  AdaConcat_s(gene, index), each row's condition from its robot's gene and its own path index, padded and packed
  (capacity = valid rows) alike. The three AdaConcats differ, so reading another stage's, or another row's index,
  changes the numbers."""
  torch.manual_seed(0)
  policy = BodyGenPolicy(CRAWLER, GeneConditioning()).double()
  obs, index, valid, _ = batch()
  gene = torch.randn(B, 32, dtype=torch.float64)
  design = policy.design_rows(obs)
  nets = [
    (policy.topology, policy.topology_head, design),
    (policy.attribute, policy.attribute_head, design),
    (policy.control, policy.control_head, obs),
  ]
  conds = [policy.ada[s](gene, index) for s in range(3)]
  assert all(not torch.allclose(conds[s], conds[t]) for s, t in [(0, 1), (0, 2), (1, 2)])
  for s, (stack, head, rows) in enumerate(nets):
    out = head(stack(rows, index, valid, functools.partial(policy.ada[s], gene, index)))
    want = [Categorical(logits=out).logits, out, out.squeeze(-1)][s]
    for capacity in (None, int(valid.sum())):
      dist = policy.distribution(s, obs, index, valid, gene, capacity)
      got = dist.logits if s == 0 else dist.mean
      assert got.shape == want.shape
      torch.testing.assert_close(got[valid], want[valid], rtol=1e-9, atol=1e-9)


def test_design_stacks_read_the_depth_one_hot_and_the_five_latents():
  """Spec 12.2: the topology and attribute stacks take the depth one-hot and the 5 latents of the row (d_in =
  max_depth + 5): columns 0..max_depth-1 and the last 5 of the D-wide row [6.3]."""
  spec = get_task("crawler")
  policy = BodyGenPolicy(spec)
  d = spec.obs_dim
  rows = torch.arange(float(d))[None, None]
  expected = list(range(spec.max_depth)) + list(range(d - 5, d))
  assert policy.design_rows(rows)[0, 0].tolist() == [float(c) for c in expected]


def test_critic_head_is_tanh_after_both_hidden_layers():
  """Spec 12.2 (critic): per-body MLP 64 -> 512 -> 256 with tanh after each layer, then Linear(256 -> 1), read at
  the root row. Worked through with the head's own weights on the stack's root features."""
  spec = get_task("cheetah")
  torch.manual_seed(0)
  critic = BodyGenCritic(spec)
  rows = torch.randn(2, 3, spec.obs_dim)
  index = torch.tensor([[0, 1, 2], [0, 1, 2]])
  valid = torch.tensor([[True, True, False], [True, True, True]])
  with torch.no_grad():
    lin1, lin2, lin3 = critic.heads[STAGE_CONTROL][0], critic.heads[STAGE_CONTROL][2], critic.heads[STAGE_CONTROL][4]
    lin3.weight.mul_(100.0)  # make the output layer matter (default init is 0.1-scaled)
    lin2.weight.mul_(5.0)  # push pre-activations into the region where tanh and other squashers differ
    root = critic.stacks[STAGE_CONTROL](rows, index, valid, root_only=True)
    expected = lin3(torch.tanh(lin2(torch.tanh(lin1(root))))).squeeze(-1)
    torch.testing.assert_close(critic.stage_value(STAGE_CONTROL, rows, index, valid), expected)
    assert (lin2(torch.tanh(lin1(root))) < -0.5).any()  # negative pre-activations are present


def test_a_block_is_pre_ln_single_head_attention_then_a_silu_mlp():
  """Spec 12.2: each block is x + Attn(LN(x)) with single-head attention, bias-carrying fused Q, K, V maps, scale
  1/sqrt(64), softmax over the unpadded keys and no output projection; then x + MLP(LN(x)) with MLP Linear(64 -> 256)
  -> SiLU -> Linear(256 -> 64). Written out with the block's own weights. (In the suite, a wrong scale, activation or
  missing MLP LN only showed as a tolerance miss of the packed-versus-padded comparisons.)"""
  torch.manual_seed(0)
  block = _Block(64, 256)
  with torch.no_grad():
    block.qkv.weight.mul_(4.0)  # sharp attention: a wrong scale shows
    block.mlp[0].weight.mul_(3.0)  # pre-activations of a few units where SiLU and GELU differ
  x = torch.randn(1, 3, 64)
  padding = torch.tensor([[False, False, True]])
  with torch.no_grad():
    ln = nn.functional.layer_norm
    a = ln(x, (64,), block.attn_norm.weight, block.attn_norm.bias)
    q, k, v = (a @ block.qkv.weight.T + block.qkv.bias).chunk(3, dim=-1)
    scores = (q @ k.transpose(1, 2)) / math.sqrt(64.0)
    scores = scores.masked_fill(padding[:, None, :], -math.inf)
    h = x + torch.softmax(scores, -1) @ v
    m = ln(h, (64,), block.mlp_norm.weight, block.mlp_norm.bias)
    hidden = m @ block.mlp[0].weight.T + block.mlp[0].bias
    expected = h + (hidden * torch.sigmoid(hidden)) @ block.mlp[2].weight.T + block.mlp[2].bias
    out = block(x, padding)
  torch.testing.assert_close(out[:, :2], expected[:, :2], rtol=1e-5, atol=1e-5)


def test_tokens_are_the_input_projection_plus_the_path_index_embedding():
  """[12.2, 4.5] each limb's token is Linear(row) + Emb(TopoPE path index) before the blocks; padded rows read 0."""
  torch.manual_seed(0)
  net = LimbTransformer(5, width=8, depth=1, mlp=16, num_index=10)
  x = torch.randn(2, 3, 5)
  index = torch.tensor([[0, 3, 7], [0, 9, 0]])
  valid = torch.tensor([[True, True, True], [True, True, False]])
  with torch.no_grad():
    tokens = net.input(x) + net.index_embedding.weight[index]
    expected = net.blocks[0](tokens, ~valid)
    out = net(x, index, valid)
    moved = net(x, torch.tensor([[0, 4, 7], [0, 9, 0]]), valid)
  torch.testing.assert_close(out[valid], expected[valid])
  assert (out[~valid] == 0).all()
  assert not torch.allclose(moved[0], out[0])  # another path index of limb 1 gives other features
