"""The env's step path makes no host round-trip (CPU check of what sync_check proves on CUDA).

A `TorchFunctionMode` sees every torch call made while it is active and fails on the ones that
synchronise on CUDA: tensors built from host data (`torch.tensor`, `as_tensor`), values read back
(`item`, `tolist`, `cpu`, `numpy`, `bool`/`int`/`float` of a tensor), data-dependent shapes
(`nonzero`, `unique`, `masked_select`) and indexing with a boolean tensor (a hidden `nonzero`).
"""

import pytest
import torch
from torch.overrides import TorchFunctionMode

from gecode_warp.env import CoDesignEnv, EnvActions

_SYNCING = {
  torch.tensor,
  torch.as_tensor,
  torch.nonzero,
  torch.unique,
  torch.masked_select,
  torch.Tensor.item,
  torch.Tensor.tolist,
  torch.Tensor.cpu,
  torch.Tensor.numpy,
  torch.Tensor.nonzero,
  torch.Tensor.unique,
  torch.Tensor.masked_select,
  torch.Tensor.__bool__,
  torch.Tensor.__int__,
  torch.Tensor.__float__,
  torch.Tensor.__index__,
}


def _has_bool_index(index) -> bool:
  parts = index if isinstance(index, tuple) else (index,)
  return any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts)


class HostSyncGuard(TorchFunctionMode):
  """Raises AssertionError on a torch call that would synchronise on CUDA."""

  def __torch_function__(self, func, types, args=(), kwargs=None):
    if func in _SYNCING:
      raise AssertionError(f"host round-trip in the step path: {func.__qualname__}")
    if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__) and _has_bool_index(args[1]):
      raise AssertionError(f"boolean-mask indexing in the step path: {func.__qualname__}")
    return func(*args, **(kwargs or {}))


def test_guard_catches_host_round_trips():
  x = torch.arange(4.0)
  for bad in (
    lambda: torch.tensor([1.0]),
    lambda: x.sum().item(),
    lambda: x[x > 1.0],
    lambda: bool(x.any()),
    lambda: torch.nonzero(x),
  ):
    with pytest.raises(AssertionError), HostSyncGuard():
      bad()
  with HostSyncGuard():
    torch.where(x > 1.0, x, 0.0).sum()  # fixed-size ops pass


@pytest.mark.parametrize("name", ["crawler", "walker-hard", "pusher", "stepper"])
def test_step_path_makes_no_host_round_trip(name):
  env = CoDesignEnv(name, 6)
  g = torch.Generator().manual_seed(0)
  n, L = env.num_worlds, env.num_limbs
  pool = [
    EnvActions(
      topology=torch.randint(0, 3, (n, L), generator=g),
      attributes=0.3 * (2 * torch.rand(n, L, 5, generator=g) - 1),
      control=2 * torch.rand(n, L, generator=g) - 1,
    )
    for _ in range(3)
  ]
  env.reset()
  env.step(pool[0])  # first step outside the guard (kernel set-up)
  with HostSyncGuard():
    env.reset()
    for k in range(12):  # topology, attribute (commit + execution reset) and control steps
      env.step(pool[k % 3])
    env.control_steps.fill_(env.spec.max_control_steps - 1)
    env.step(pool[0])  # truncation: final observations and auto-reset
  assert int(env.stage.eq(0).sum()) == n


def test_bodygen_rollout_and_batch_make_no_host_round_trip():
  from gecode_warp.config import PPOConfig
  from gecode_warp.ppo.bodygen import BodyGenPPO

  env = CoDesignEnv("cheetah", 6)
  ppo = BodyGenPPO(env, PPOConfig(batch=60, minibatch=32, passes=1))
  env.reset()
  ppo.collect()  # a warm-up epoch
  ppo.update(ppo.build_batch())
  with HostSyncGuard():
    ppo.collect()
    batch = ppo.build_batch()
  assert batch.valid.dtype == torch.bool and batch.advantage.shape == batch.valid.shape
