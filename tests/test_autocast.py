"""`PPOConfig.bf16_autocast`: the networks run in bfloat16, what PPO computes from them stays float32 and near the
float32 run's numbers (bfloat16 keeps 8 significant bits)."""

import torch


def test_autocast_outputs_are_float32_and_near_float32(twin_learners):
  env, full, half = twin_learners(bf16_autocast=True)
  obs = env.obs
  rows = full.obs_norm(obs.limb_obs)
  for stage in range(3):
    with half.autocast():
      dist = half.policy.distribution(stage, rows, obs.limb_index, obs.limb_valid)
      value = half.critic.stage_value(stage, rows, obs.limb_index, obs.limb_valid)
    reference = full.policy.distribution(stage, rows, obs.limb_index, obs.limb_valid)
    params = dist.logits if stage == 0 else dist.mean
    assert params.dtype == torch.float32 and value.dtype == torch.float32
    expected = reference.logits if stage == 0 else reference.mean
    assert 0 < (params - expected).abs().max() < 0.02  # the stacks did run in bfloat16, to bfloat16 precision
    torch.testing.assert_close(
      value, full.critic.stage_value(stage, rows, obs.limb_index, obs.limb_valid), atol=0.02, rtol=0
    )
  actions, log_prob = half.act(obs)
  assert log_prob.dtype == torch.float32 and actions.attributes.dtype == torch.float32


def test_autocast_update_tracks_the_float32_update(twin_learners, twin_update):
  _, full, half = twin_learners(bf16_autocast=True)
  start = [p.detach().clone() for p in full.policy.parameters()]
  _, expected, result = twin_update(full, half)
  for key, value in expected.items():
    assert torch.isfinite(result[key]), key
    torch.testing.assert_close(result[key], value, rtol=0.05, atol=0.01, msg=key)
  assert all(p.dtype == torch.float32 for p in half.policy.parameters())
  steps = [
    torch.cat([(p.detach() - p0).flatten() for p, p0 in zip(ppo.policy.parameters(), start, strict=True)])
    for ppo in (full, half)
  ]
  cosine = torch.nn.functional.cosine_similarity(steps[0], steps[1], dim=0)
  assert cosine > 0.9  # the policy moved the same way
