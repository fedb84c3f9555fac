"""CUDA graphs change no numbers: the graphed env step against the eager one (within the GPU physics' run-to-run
noise), graphed minibatch steps against eager ones (both need a CUDA device: run them on the GPU machine); optimiser
states saved by a graphed run load into an eager one (CPU)."""

import dataclasses

import pytest
import torch

from gecode_warp.config import PPOConfig
from gecode_warp.env import CoDesignEnv, EnvActions
from gecode_warp.morphogene.genes import MorphogeneConfig
from gecode_warp.morphogene.rae import MorphologyEncoder, RAEConfig
from gecode_warp.ppo.bodygen import BodyGenPPO
from gecode_warp.ppo.gecode import GeCodePPO
from gecode_warp.ppo.minibatch_graphs import WARMUP

NORMS = ("obs_norm", "design_scale", "control_scale")
cuda_only = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")


def _step_terms(env, out) -> dict[str, torch.Tensor]:
  """What a step hands a trainer, plus the physics state, as float tensors."""
  obs, reward, terminated, truncated, info = out
  terms = {"reward": reward, "terminated": terminated, "truncated": truncated, "limb_obs": obs.limb_obs}
  terms |= {"limb_valid": obs.limb_valid, "qpos": env.qpos, "qvel": env.qvel}
  terms |= {key: info[key] for key in ("episode_done", "episode_return", "design_committed")}
  return {key: value.float().nan_to_num(posinf=1e30, neginf=-1e30) for key, value in terms.items()}


@cuda_only
@pytest.mark.parametrize("task", ["crawler", "stepper"])
def test_graphed_env_step_matches_eager(task):
  """40 steps (design commits, resets, terminations) of the step graph against the same env stepped eagerly.

  mujoco_warp's GPU step is not bitwise reproducible (contact order and solver sums follow atomics), and contact
  dynamics grow those last-bit differences, so two eager envs drift apart too. Each step's graphed-vs-eager gap
  must stay within that noise floor: below 1e-4 while the two eager envs agree, and at most 100x their largest gap
  so far once they drift. A graph that replays stale inputs, skips a reset or repeats random draws breaks the
  first bound within a few steps.
  """
  n = 128
  graphed = CoDesignEnv(task, n, device="cuda", seed=1, step_graph=True)
  eager = [CoDesignEnv(task, n, device="cuda", seed=1, cuda_graph=False) for _ in range(2)]
  gen = torch.Generator(device="cuda").manual_seed(0)
  for env in (graphed, *eager):
    env.reset()
  floor: dict[str, float] = {}
  rows = []
  for t in range(40):
    actions = EnvActions(
      topology=torch.randint(0, 3, (n, graphed.num_limbs), device="cuda", generator=gen),
      attributes=0.3 * (2 * torch.rand(n, graphed.num_limbs, 5, device="cuda", generator=gen) - 1),
      control=2 * torch.rand(n, graphed.num_limbs, device="cuda", generator=gen) - 1,
    )
    g, a, b = (_step_terms(env, env.step(actions)) for env in (graphed, *eager))
    for key in g:
      gap, noise = (g[key] - a[key]).abs().max().item(), (b[key] - a[key]).abs().max().item()
      floor[key] = max(floor.get(key, 0.0), noise)
      rows.append(f"step {t:2d} {key:16s} graphed-eager {gap:.3e}  eager-eager {noise:.3e}")
      assert gap <= 1e-4 + 100.0 * floor[key], "\n".join(rows[-60:])
  assert graphed._step_graph is not None and all(env._step_graph is None for env in eager)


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


def _learner(algo: str, env: CoDesignEnv, cfg: PPOConfig) -> BodyGenPPO:
  """BodyGen's learner, or GeCode's with an untrained encoder (the update does not depend on its training)."""
  if algo == "bodygen":
    return BodyGenPPO(env, cfg)
  encoder = MorphologyEncoder(env.num_limbs, RAEConfig(), env.spec.name).to(env.device).eval().requires_grad_(False)
  return GeCodePPO(env, cfg, encoder, MorphogeneConfig())


@cuda_only
@pytest.mark.parametrize("algo", ["bodygen", "gecode"])
def test_graphed_update_matches_eager(algo):
  env = CoDesignEnv("crawler", 256, device="cuda", seed=0)
  env.reset()
  cfg = PPOConfig(batch=8192, minibatch=256, passes=3, cuda_graphs=True)
  torch.manual_seed(0)
  graphed = _learner(algo, env, cfg)
  eager = _learner(algo, env, dataclasses.replace(cfg, cuda_graphs=False))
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
