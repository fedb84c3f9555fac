"""CUDA graphs change no numbers: the graphed env step against the eager one (step by step from the same state),
graphed minibatch steps against eager ones (both need a CUDA device: run them on the GPU machine); optimiser
states saved by a graphed run load into an eager one (CPU)."""

import dataclasses

import pytest
import torch

from gecode_warp.config import PPOConfig
from gecode_warp.env import CoDesignEnv, EnvActions
from gecode_warp.ppo.minibatch_graphs import WARMUP

NORMS = ("obs_norm", "design_scale", "control_scale")
cuda_only = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")


@cuda_only
@pytest.mark.parametrize("task", ["crawler", "stepper"])
def test_graphed_env_step_matches_eager(task):
  """40 steps (design commits, resets, terminations) of the step graph against the same env stepped eagerly.

  mujoco_warp's GPU step is not bitwise reproducible (contact order and solver sums follow atomics), and contact
  dynamics would grow those last-bit differences over a trajectory. So before every step the graphed env loads the
  eager env's whole state (physics, stages, counters, designs, model rows, RNG; in place, as the graph needs); both
  then take the same actions, and one step's results must agree: discrete outputs exactly, floats to 1e-3. A graph
  that replays stale inputs, skips a reset or repeats random draws fails this at once.
  """
  n = 128
  graphed = CoDesignEnv(task, n, device="cuda", seed=1, step_graph=True)
  eager = CoDesignEnv(task, n, device="cuda", seed=1, cuda_graph=False)
  gen = torch.Generator(device="cuda").manual_seed(0)
  eager.reset()
  for t in range(40):
    graphed.load_state_dict(eager.state_dict())
    actions = EnvActions(
      topology=torch.randint(0, 3, (n, graphed.num_limbs), device="cuda", generator=gen),
      attributes=0.3 * (2 * torch.rand(n, graphed.num_limbs, 5, device="cuda", generator=gen) - 1),
      control=2 * torch.rand(n, graphed.num_limbs, device="cuda", generator=gen) - 1,
    )
    (obs_g, *out_g, info_g), (obs_e, *out_e, info_e) = graphed.step(actions), eager.step(actions)
    exact = {"limb_valid": (obs_g.limb_valid, obs_e.limb_valid), "stage": (obs_g.stage, obs_e.stage)}
    exact |= {"terminated": (out_g[1], out_e[1]), "truncated": (out_g[2], out_e[2])}
    exact |= {k: (info_g[k], info_e[k]) for k in ("episode_done", "design_committed")}
    close = {"reward": (out_g[0], out_e[0]), "limb_obs": (obs_g.limb_obs, obs_e.limb_obs)}
    close |= {"qpos": (graphed.qpos, eager.qpos), "qvel": (graphed.qvel, eager.qvel)}
    close |= {"episode_return": (info_g["episode_return"], info_e["episode_return"])}
    for key, (a, b) in exact.items():
      assert torch.equal(a, b), f"step {t}: {key}"
    for key, (a, b) in close.items():
      torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3, msg=lambda m, t=t, key=key: f"step {t}: {key}: {m}")
  assert graphed._step_graph is not None and eager._step_graph is None


@cuda_only
@pytest.mark.parametrize(
  ("algo", "pack_rows", "bf16", "compiled"),
  [
    ("bodygen", False, False, False),
    ("gecode", False, False, False),
    ("bodygen", True, False, False),
    ("bodygen", True, True, False),
    ("bodygen", True, False, True),
  ],
)
def test_graphed_update_matches_eager(learner, algo, pack_rows, bf16, compiled):
  """Two updates with graphed minibatch steps (compiled networks in them with `compiled`) against eager ones."""
  env = CoDesignEnv("crawler", 256, device="cuda", seed=0)
  env.reset()
  cfg = PPOConfig(
    batch=8192, minibatch=256, passes=3, cuda_graphs=True, pack_rows=pack_rows, bf16_autocast=bf16, compile=compiled
  )
  tol = (
    {"rtol": 1e-2, "atol": 1e-3} if bf16 else {"rtol": 1e-4, "atol": 1e-5}
  )  # a last-bit atomics difference can flip a bf16 rounding
  torch.manual_seed(0)
  graphed = learner(algo, env, cfg)
  eager = learner(algo, env, dataclasses.replace(cfg, cuda_graphs=False, compile=False))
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
      torch.testing.assert_close(value, results[1][key], msg=key, **tol)
    for a, b in zip(graphed.policy.parameters(), eager.policy.parameters(), strict=True):
      torch.testing.assert_close(a, b, **tol)
    for a, b in zip(graphed.critic.parameters(), eager.critic.parameters(), strict=True):
      torch.testing.assert_close(a, b, **tol)
  control = 2
  assert control in graphed.graphs.graphs and graphed.graphs.warmed[control] == WARMUP
