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


def _step_outputs(env: CoDesignEnv, actions: EnvActions) -> tuple[dict, dict]:
  """One step's discrete outputs and float outputs (each [N, ...]) of `env`."""
  obs, reward, terminated, truncated, info = env.step(actions)
  exact = {"limb_valid": obs.limb_valid, "stage": obs.stage, "terminated": terminated, "truncated": truncated}
  exact |= {k: info[k] for k in ("episode_done", "design_committed")}
  close = {"reward": reward, "limb_obs": obs.limb_obs, "qpos": env.qpos, "qvel": env.qvel}
  return exact, close | {"episode_return": info["episode_return"]}


def _world_gap(a: dict, b: dict) -> torch.Tensor:
  """[N] largest absolute difference of any float output between two steps' results."""
  return torch.stack([(a[k] - b[k]).abs().reshape(len(a[k]), -1).amax(1) for k in a]).amax(0)


@cuda_only
@pytest.mark.parametrize("task", ["crawler", "stepper", "terraincrosser"])
def test_graphed_env_step_matches_eager(task):
  """40 steps (design commits, resets, terminations) of the step graph against the same env stepped eagerly.

  mujoco_warp's GPU step is not bitwise reproducible (contact order and solver sums follow atomics), and contact
  dynamics would grow those last-bit differences over a trajectory. So before every step the graphed env and a second
  eager env load the first eager env's whole state (physics, stages, counters, designs, model rows, RNG; in place, as
  the graph needs); all three then take the same actions. Discrete outputs must agree exactly. A float output more
  than 1e-3 off the first eager env's marks a world-step as off: the graphed env may have no more of those than twice
  the second eager env's, plus 10 (of 5,120). Crawler's eager steps agree to 3e-5; on stepping terrain contacts make
  a few world-steps differ even between two eager envs (0.4 in qvel, in 8 of 40 steps, seen on an H100), and the graph's
  differ as often. A graph that replays stale inputs, skips a reset or repeats random draws puts a whole step off.
  """
  n = 128
  graphed = CoDesignEnv(task, n, device="cuda", seed=1, step_graph=True)
  eager, twin = (CoDesignEnv(task, n, device="cuda", seed=1, cuda_graph=False) for _ in range(2))
  gen = torch.Generator(device="cuda").manual_seed(0)
  eager.reset()
  off = torch.zeros(2, dtype=torch.int64, device="cuda")  # world-steps off: graphed env, second eager env
  for t in range(40):
    state = eager.state_dict()
    graphed.load_state_dict(state)
    twin.load_state_dict(state)
    actions = EnvActions(
      topology=torch.randint(0, 3, (n, graphed.num_limbs), device="cuda", generator=gen),
      attributes=0.3 * (2 * torch.rand(n, graphed.num_limbs, 5, device="cuda", generator=gen) - 1),
      control=2 * torch.rand(n, graphed.num_limbs, device="cuda", generator=gen) - 1,
    )
    (exact_g, close_g), (_, close_t), (exact_e, close_e) = (
      _step_outputs(env, actions) for env in (graphed, twin, eager)
    )
    for key, value in exact_g.items():
      assert torch.equal(value, exact_e[key]), f"step {t}: {key}"
    off += torch.stack([(_world_gap(close, close_e) > 1e-3).sum() for close in (close_g, close_t)])
  graph_off, twin_off = off.tolist()
  assert twin_off <= 0.05 * 40 * n, f"{twin_off} of {40 * n} world-steps differ between two eager envs"
  assert graph_off <= 2 * twin_off + 10, f"{graph_off} world-steps off with the graph, {twin_off} between eager envs"
  assert graphed._step_graph is not None and eager._step_graph is None


@cuda_only
@pytest.mark.parametrize(
  ("algo", "pack_rows", "bf16", "compiled", "critic_stream"),
  [
    ("bodygen", False, False, False, False),
    ("gecode", False, False, False, False),
    ("bodygen", True, False, False, False),
    ("bodygen", True, True, False, False),
    ("bodygen", True, False, True, False),
    ("gecode", True, False, True, True),  # the trainer's CUDA defaults
  ],
)
def test_graphed_update_matches_eager(learner, assert_same_networks, algo, pack_rows, bf16, compiled, critic_stream):
  """Two updates with graphed minibatch steps (compiled networks in them with `compiled`, the critic steps on a side
  stream with `critic_stream`; mixed-stage minibatches masked) against eager ones (one stream, mixed-stage minibatches
  sliced)."""
  env = CoDesignEnv("crawler", 256, device="cuda", seed=0)
  env.reset()
  cfg = PPOConfig(
    batch=8192,
    minibatch=256,
    passes=3,
    cuda_graphs=True,
    pack_rows=pack_rows,
    bf16_autocast=bf16,
    compile=compiled,
    critic_stream=critic_stream,
  )
  tol = {"rtol": 1e-2, "atol": 1e-3} if bf16 else {"rtol": 1e-4, "atol": 1e-5}  # atomics can flip a bf16 rounding
  torch.manual_seed(0)
  graphed = learner(algo, env, cfg)
  eager = learner(algo, env, dataclasses.replace(cfg, cuda_graphs=False, compile=False, critic_stream=False))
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
    assert_same_networks(eager, graphed, stray=1e-3, **tol)  # masked steps sum whole minibatches, with zero rows
  control = (2,)
  assert control in graphed.graphs.graphs and graphed.graphs.warmed[control] == WARMUP
  assert any(len(stages) > 1 for stages in graphed.graphs.warmed)  # mixed-stage minibatches took the masked step
