"""`PPOConfig.compile`: the update's policy and critic evaluations run inductor-compiled, with the eager numbers."""

import pytest
import torch
from torch._dynamo.utils import counters

from gecode_warp.config import PPOConfig


@pytest.mark.parametrize("algo", ["bodygen", "gecode"])
def test_compiled_update_matches_eager(twin_learners, twin_update, assert_same_networks, algo):
  """One update of crawler (design and control minibatches, some mixed, rows packed) compiled against eager; GeCode's
  evaluations carry the AdaConcat conditions."""
  torch._dynamo.reset()
  counters.clear()
  _, eager, compiled = twin_learners(algo, compile=True, pack_rows=True)
  _, expected, result = twin_update(eager, compiled)
  assert counters["stats"]["unique_graphs"] >= 2  # both evaluations were captured, without falling back to eager
  assert not counters["graph_break"]
  for key, value in expected.items():
    torch.testing.assert_close(result[key], value, rtol=1e-4, atol=1e-5, msg=key)
  assert_same_networks(eager, compiled, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("compile_flag", "expected"), [(None, False), (True, True), (False, False)])
def test_compile_is_on_by_default_with_cuda_only(learner, cheetah_env, compile_flag, expected):
  """`PPOConfig.compile` None (the default) compiles the update's networks on CUDA only: eager on this CPU env."""
  ppo = learner("bodygen", cheetah_env(2), PPOConfig(batch=4, minibatch=2, passes=1, compile=compile_flag))
  assert (ppo._compiled is not None) == expected
