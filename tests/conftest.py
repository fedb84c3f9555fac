"""Test set-up: everything runs on the Warp CPU device, without Warp's per-module log lines."""

import dataclasses

import pytest
import torch
import warp as wp

from gecode_warp.config import PPOConfig
from gecode_warp.env import CoDesignEnv
from gecode_warp.morphogene.genes import MorphogeneConfig
from gecode_warp.morphogene.rae import MorphologyEncoder, RAEConfig
from gecode_warp.ppo.bodygen import BodyGenPPO
from gecode_warp.ppo.gecode import GeCodePPO
from gecode_warp.tasks import get_task

wp.config.log_level = wp.LOG_WARNING


def _learner(algo: str, env: CoDesignEnv, cfg: PPOConfig) -> BodyGenPPO:
  if algo == "bodygen":
    return BodyGenPPO(env, cfg)
  encoder = MorphologyEncoder(env.num_limbs, RAEConfig(), env.spec.name).to(env.device).eval().requires_grad_(False)
  return GeCodePPO(env, cfg, encoder, MorphogeneConfig())


@pytest.fixture(scope="session")
def cheetah_env():
  """`make(worlds, control_steps=2)`: a reset Cheetah env (seed 0) whose episodes are truncated after `control_steps`
  control steps, so an episode is 6 design and `control_steps` control transitions."""

  def make(worlds: int, control_steps: int = 2) -> CoDesignEnv:
    env = CoDesignEnv(dataclasses.replace(get_task("cheetah"), max_control_steps=control_steps), worlds, seed=0)
    env.reset()
    return env

  return make


@pytest.fixture
def learner():
  """`learner(algo, env, cfg)`: BodyGen's learner ("bodygen"), or GeCode's ("gecode") with an untrained encoder (the
  update does not depend on its training) and the default Morphogene settings."""
  return _learner


@pytest.fixture
def twin_learners():
  """`make(algo="bodygen", **changes)` -> (env, reference, variant): two learners (see `learner`) on one fresh
  Crawler env of 8 worlds (batch 160, minibatch 32, 2 passes, padded rows), the variant's `PPOConfig` with `changes`,
  both with the reference's networks."""

  def make(algo="bodygen", **changes):
    env = CoDesignEnv("crawler", 8, seed=0)
    env.reset()
    cfg = PPOConfig(batch=160, minibatch=32, passes=2, pack_rows=False)
    torch.manual_seed(0)
    reference = _learner(algo, env, cfg)
    variant = _learner(algo, env, dataclasses.replace(cfg, **changes))
    for name in ("policy", "critic"):
      getattr(variant, name).load_state_dict(getattr(reference, name).state_dict())
    return env, reference, variant

  return make


def _without_key_bias(name: str, param: torch.Tensor) -> torch.Tensor:
  """`param`, less the key third of an attention map's bias (`...qkv.bias`)."""
  if not name.endswith("qkv.bias"):
    return param
  width = param.shape[0] // 3
  return torch.cat([param[:width], param[2 * width :]])


@pytest.fixture
def assert_same_networks():
  """`check(a, b, stray=0.0, **tol)`: the policy and critic parameters of learners a and b agree (`assert_close` with
  `tol`), all but the key third of each attention map's bias. The key bias adds one constant to all of a query's
  scores, so softmax makes its true gradient 0 and its Adam steps follow the gradient's rounding noise alone: any other
  order of float sums (compiled kernels, packed rows) moves it by up to about the learning rate (1.9e-4 after two
  updates, seen on an H100; 1.5e-5 on the CPU with packed rows). Any other weight whose gradient cancels to about 0
  does the same, more rarely: `stray` is the fraction of a tensor's elements that may miss `tol`, each by at most its
  optimiser's learning rate (the H100's masked mixed-stage steps, 2026-12-25: 1 of 16,384, by 3.7e-5 at 5e-5)."""

  def check(a, b, stray=0.0, **tol):
    for net, lr in (("policy", a.cfg.policy_lr), ("critic", a.cfg.value_lr)):
      for (name, x), y in zip(getattr(a, net).named_parameters(), getattr(b, net).parameters(), strict=True):
        got, want = _without_key_bias(name, y), _without_key_bias(name, x)
        missed = ~torch.isclose(got, want, **tol)
        if missed.sum() <= stray * missed.numel() and bool(((got - want)[missed].abs() <= lr).all()):
          continue
        torch.testing.assert_close(got, want, msg=lambda m, key=f"{net}.{name}": f"{key}: {m}", **tol)

  return check


@pytest.fixture
def twin_update():
  """`run(reference, variant, seed=0)` -> (batch, reference losses, variant losses): one rollout of the reference and
  its batch, whose normalisers the variant then loads, and one update of each learner on that batch under `seed`."""

  def run(reference, variant, seed=0):
    reference.collect()
    batch = reference.build_batch()
    for name in ("obs_norm", "design_scale", "control_scale"):
      getattr(variant, name).load_state_dict(getattr(reference, name).state_dict())
    results = []
    for ppo in (reference, variant):
      torch.manual_seed(seed)
      results.append(ppo.update(batch))
    return batch, *results

  return run
