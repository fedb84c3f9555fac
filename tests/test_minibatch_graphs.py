"""CUDA-graphed minibatch steps train like eager ones (needs a CUDA device: run it on the GPU machine), and optimiser
states saved by a graphed run load into an eager one."""

import dataclasses

import pytest
import torch

from gecode_warp.config import PPOConfig
from gecode_warp.env import CoDesignEnv
from gecode_warp.ppo.bodygen import BodyGenPPO
from gecode_warp.ppo.minibatch_graphs import WARMUP

NORMS = ("obs_norm", "design_scale", "control_scale")


def test_graphed_optimiser_state_loads_into_an_eager_run():
  env = CoDesignEnv("cheetah", 4)
  env.reset()
  ppo = BodyGenPPO(env, PPOConfig(batch=32, minibatch=16, passes=1))
  ppo.collect()
  ppo.update(ppo.build_batch())
  saved = [opt.state_dict() for opt in (ppo.policy_opt, ppo.value_opt)]
  for state in saved:  # as a CUDA run with graphs writes it
    for group in state["param_groups"]:
      group["capturable"] = True
  ppo.load_optimizers(*saved)
  assert all(g["capturable"] is False for opt in (ppo.policy_opt, ppo.value_opt) for g in opt.param_groups)
  before = [p.clone() for p in ppo.critic.parameters()]
  ppo.collect()
  ppo.update(ppo.build_batch())
  assert any(not torch.equal(a, b) for a, b in zip(before, ppo.critic.parameters(), strict=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")
def test_graphed_update_matches_eager():
  env = CoDesignEnv("crawler", 256, device="cuda", seed=0)
  env.reset()
  cfg = PPOConfig(batch=8192, minibatch=256, passes=3)
  torch.manual_seed(0)
  graphed = BodyGenPPO(env, cfg)
  eager = BodyGenPPO(env, dataclasses.replace(cfg, cuda_graphs=False))
  assert graphed.graphs is not None and eager.graphs is None
  for epoch in range(2):  # the second update replays graphs captured in the first
    graphed.collect()
    batch = graphed.build_batch()
    for name in NORMS + (("policy", "critic") if epoch == 0 else ()):  # the batch's normalisers; one start
      getattr(eager, name).load_state_dict(getattr(graphed, name).state_dict())
    results = []
    for ppo in (graphed, eager):
      torch.manual_seed(epoch)
      results.append(ppo.update(batch))
    for key, value in results[0].items():
      torch.testing.assert_close(value, results[1][key], rtol=1e-4, atol=1e-5, msg=key)
    for a, b in zip(graphed.policy.parameters(), eager.policy.parameters(), strict=True):
      torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    for a, b in zip(graphed.critic.parameters(), eager.critic.parameters(), strict=True):
      torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
  control = 2
  assert control in graphed.graphs.graphs and graphed.graphs.warmed[control] == WARMUP
