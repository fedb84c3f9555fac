"""Adapters: the gymnasium 1.x VectorEnv and rsl_rl 2.x VecEnv contracts over `CoDesignEnv` (CPU, cheetah)."""

import dataclasses
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_reset_return_type, check_reset_seed_determinism, data_equivalence
from gymnasium.utils.passive_env_checker import (
  check_action_space,
  check_obs,
  check_observation_space,
  data_shares_objects,
  env_reset_passive_checker,
)
from gymnasium.vector.utils import batch_space
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from gecode_warp.adapters import (
  OBS_KEYS,
  GymVectorEnv,
  RslRlVecEnv,
  env_actions_to_flat,
  flat_to_env_actions,
)
from gecode_warp.env import CoDesignEnv, EnvActions
from gecode_warp.tasks import get_task

N = 2
TASK = "cheetah"
DESIGN_STEPS = 6  # 5 topology steps + 1 attribute step
MAX_STEPS = 80  # a zero-control cheetah falls below its min height ~42 control steps after the design steps


def _cheetah(**changes):
  spec = get_task(TASK)
  return dataclasses.replace(spec, **changes) if changes else spec


def _zero_gym_actions(venv):
  L = venv.env.num_limbs
  return {
    "topology": np.zeros((N, L), np.int64),
    "attributes": np.zeros((N, L, 5), np.float32),
    "control": np.zeros((N, L), np.float32),
  }


@pytest.fixture(scope="module")
def venv():
  env = GymVectorEnv(CoDesignEnv(TASK, N, "cpu"))
  yield env
  env.close()


# ---------------------------------------------------------------------------------- gymnasium
def test_gym_spaces_and_metadata(venv):
  L, D = venv.env.num_limbs, venv.env.obs_dim
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    check_observation_space(venv.single_observation_space)
    check_action_space(venv.single_action_space)
  assert isinstance(venv, gym.vector.VectorEnv) and venv.num_envs == N
  assert venv.metadata["autoreset_mode"] is gym.vector.AutoresetMode.SAME_STEP
  assert venv.observation_space == batch_space(venv.single_observation_space, N)
  assert venv.action_space == batch_space(venv.single_action_space, N)
  obs_space, act_space = venv.single_observation_space, venv.single_action_space
  assert set(obs_space.spaces) == set(OBS_KEYS)
  assert (obs_space["limb_obs"].shape, obs_space["limb_obs"].dtype) == ((L, D), np.float32)
  assert (obs_space["limb_valid"].shape, obs_space["limb_valid"].dtype) == ((L,), np.bool_)
  assert (obs_space["limb_index"].low.min(), obs_space["limb_index"].high.max()) == (0, 255)
  assert obs_space["limb_index"].dtype == np.int64 and obs_space["limb_depth"].dtype == np.int64
  assert obs_space["stage"] == gym.spaces.Discrete(3)
  assert act_space["topology"] == gym.spaces.MultiDiscrete([3] * L)
  assert act_space["attributes"].shape == (L, 5) and act_space["control"].shape == (L,)
  sample = venv.action_space.sample()
  assert sample["topology"].shape == (N, L) and sample["attributes"].shape == (N, L, 5)
  # Cheetah: L = 14 slots at depths 0..3; attribute deltas in [-2, 2] (a period-4 fold reaches every latent), control
  # in the motors' range [-1, 1] [6.5]
  assert (obs_space["limb_depth"].low.min(), obs_space["limb_depth"].high.max()) == (0, 3)
  assert (obs_space["slot_of_row"].low.min(), obs_space["slot_of_row"].high.max()) == (0, L - 1)
  assert (act_space["attributes"].low.min(), act_space["attributes"].high.max()) == (-2.0, 2.0)
  assert (act_space["control"].low.min(), act_space["control"].high.max()) == (-1.0, 1.0)


def test_gym_reset_and_step_contract(venv):
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    check_reset_return_type(venv)
    check_reset_seed_determinism(venv)
    obs, info = env_reset_passive_checker(venv, seed=3)
  assert info == {}
  for key, space in venv.observation_space.spaces.items():
    assert obs[key].shape == space.shape and obs[key].dtype == space.dtype, key
  assert (obs["stage"] == 0).all() and obs in venv.observation_space
  obs_again, _ = venv.reset(seed=3)
  assert data_equivalence(obs, obs_again, exact=True) and not data_shares_objects(obs, obs_again)

  venv.action_space.seed(0)
  previous = (obs, info)
  for t in range(DESIGN_STEPS + 2):  # through the design stage into control, random actions
    result = venv.step(venv.action_space.sample())
    assert isinstance(result, tuple) and len(result) == 5
    obs, rewards, terminations, truncations, infos = result
    with warnings.catch_warnings():
      warnings.simplefilter("error")
      check_obs(obs, venv.observation_space, "step")
    assert obs in venv.observation_space
    assert rewards.shape == (N,) and rewards.dtype == np.float64
    assert terminations.shape == truncations.shape == (N,)
    assert terminations.dtype == truncations.dtype == np.bool_
    assert isinstance(infos, dict) and infos["_design_committed"].all()
    assert infos["design_committed"].all() == (t == DESIGN_STEPS - 1)
    assert not data_shares_objects(previous, (obs, infos))
    previous = (obs, infos)
  assert (obs["stage"] == 2).all() and np.isfinite(obs["limb_obs"]).all() and (rewards != 0).all()


def test_gym_same_step_autoreset_on_termination(venv):
  stats = RecordEpisodeStatistics(venv)
  obs0, _ = stats.reset(seed=0)
  returns = np.zeros(N)
  actions = _zero_gym_actions(venv)
  obs = obs0
  for t in range(1, MAX_STEPS + 1):
    prev_obs = obs
    obs, rewards, terminations, truncations, infos = stats.step(actions)
    returns += rewards
    done = terminations | truncations
    if done.any():
      steps = t
      break
    assert "final_obs" not in infos and "_final_obs" not in infos
  else:
    pytest.fail(f"no cheetah world terminated within {MAX_STEPS} zero-control steps")
  assert DESIGN_STEPS < steps and terminations[done].all() and not truncations.any()
  # the finished worlds' last observation, in the single-world space
  np.testing.assert_array_equal(infos["_final_obs"], done)
  for i in range(N):
    final = infos["final_obs"][i]
    if not done[i]:
      assert final is None
      continue
    assert final in venv.single_observation_space and final["stage"] == 2
    np.testing.assert_array_equal(final["limb_valid"], prev_obs["limb_valid"][i])
    # the returned observation is already the next episode's first one
    assert obs["stage"][i] == 0
    for key in OBS_KEYS:
      np.testing.assert_array_equal(obs[key][i], obs0[key][i])
  np.testing.assert_array_equal(infos["_final_info"], done)
  final_info = infos["final_info"]
  np.testing.assert_array_equal(final_info["_episode_length"], done)
  np.testing.assert_array_equal(final_info["episode_length"][done], steps)
  np.testing.assert_allclose(final_info["episode_return"][done], returns[done], rtol=1e-5)
  # gymnasium's own SAME_STEP episode statistics agree
  np.testing.assert_array_equal(infos["_episode"], done)
  np.testing.assert_array_equal(infos["episode"]["l"][done], steps)
  np.testing.assert_allclose(infos["episode"]["r"][done], returns[done], rtol=1e-5)
  # the next step is the first design step of the new episode
  obs, rewards, terminations, truncations, infos = stats.step(actions)
  assert (obs["stage"][done] == 0).all() and (rewards[done] == 0).all() and not terminations[done].any()
  assert not infos.get("_final_obs", np.zeros(N, bool))[done].any()


def test_gym_reset_seed_reseeds_the_reset_noise(venv):
  """`reset(seed=s)` reseeds the execution-reset noise: the same seed gives the same noisy first control state, another
  seed another one."""
  states = []
  for seed in (3, 3, 4):
    venv.reset(seed=seed)
    for _ in range(6):
      obs, *_ = venv.step(_zero_gym_actions(venv))
    assert (obs["stage"] == 2).all()
    states.append(venv.env.qpos.clone())
  assert torch.equal(states[0], states[1]) and not torch.equal(states[0], states[2])


def test_gym_final_entries_only_for_finished_worlds(venv):
  """When one world ends, `final_obs` holds its observation and None for the others, and `final_info` reports only
  its return and length (0 elsewhere, masked out)."""
  venv.reset(seed=1)
  actions = _zero_gym_actions(venv)
  for _ in range(7):  # 6 design steps and a control step: both worlds have a non-zero return
    venv.step(actions)
  venv.env.qpos[1, 1] = 2.5  # world 1 ends by the height bound
  _, rewards, terminations, truncations, infos = venv.step(actions)
  assert terminations.tolist() == [False, True] and not truncations.any()
  assert infos["final_obs"][0] is None and infos["final_obs"][1]["stage"] == 2
  assert infos["_final_info"].tolist() == [False, True]
  assert infos["final_info"]["episode_return"][0] == 0.0 and infos["final_info"]["episode_length"].tolist() == [0, 8]


def test_gym_truncation_sets_final_obs():
  venv = GymVectorEnv(CoDesignEnv(_cheetah(max_control_steps=3), N, "cpu"))
  venv.reset(seed=0)
  actions = _zero_gym_actions(venv)
  for _ in range(DESIGN_STEPS + 2):
    _, _, terminations, truncations, infos = venv.step(actions)
    assert not (terminations | truncations).any() and "final_obs" not in infos
  obs, _, terminations, truncations, infos = venv.step(actions)
  assert truncations.all() and not terminations.any()
  assert infos["_final_obs"].all() and all(f["stage"] == 2 for f in infos["final_obs"])
  np.testing.assert_array_equal(infos["final_info"]["episode_length"], DESIGN_STEPS + 3)
  assert (obs["stage"] == 0).all()


# ------------------------------------------------------------------------------------- rsl_rl
def test_flat_action_layout():
  L = 3
  flat = torch.randn(N, L * 7)
  flat.view(N, L, 7)[..., 6] = torch.tensor([[-0.7, 0.6, 1.4], [1.6, 3.2, 0.2]])
  actions = flat_to_env_actions(flat, L)
  per_limb = flat.view(N, L, 7)
  torch.testing.assert_close(actions.control, per_limb[..., 0])
  torch.testing.assert_close(actions.attributes, per_limb[..., 1:6])
  assert actions.topology.dtype == torch.int64
  assert actions.topology.tolist() == [[0, 1, 1], [2, 2, 0]]
  back = env_actions_to_flat(actions)
  torch.testing.assert_close(back.view(N, L, 7)[..., :6], per_limb[..., :6])
  assert back.view(N, L, 7)[..., 6].tolist() == [[0.0, 1.0, 1.0], [2.0, 2.0, 0.0]]
  with pytest.raises(ValueError, match=r"actions must have shape \[N, 21\], got \[2, 22\]"):
    flat_to_env_actions(torch.zeros(N, L * 7 + 1), L)
  with pytest.raises(ValueError, match=r"actions must have shape \[3, 21\], got \[2, 21\]"):
    flat_to_env_actions(flat, L, num_worlds=3)
  flat.view(N, L, 7)[0, 0, 6] = float("nan")
  assert flat_to_env_actions(flat, L).topology[0, 0].item() == 0  # NaN is a no-op
  with pytest.raises(TypeError, match="actions must be a torch.Tensor, got ndarray"):
    flat_to_env_actions(np.zeros((N, L * 7)), L)


def test_flat_topology_rounds_halves_to_even():
  """The topology column rounds halves to the even class (as `torch.round`): 0.5 -> 0, 1.5 -> 2, 2.5 -> 2, -0.5 -> 0,
  not half up (which would make 0.5 an add-a-child, class 1)."""
  flat = torch.zeros(1, 4 * 7)
  flat.view(1, 4, 7)[0, :, 6] = torch.tensor([0.5, 1.5, 2.5, -0.5])
  assert flat_to_env_actions(flat, 4).topology.tolist() == [[0, 2, 2, 0]]


def _with(array, index, value):
  """A copy of `array` with one entry set."""
  out = array.copy()
  out[index] = value
  return out


def test_gym_step_rejects_actions_outside_its_space(venv):
  venv.reset(seed=0)
  good = _zero_gym_actions(venv)
  cases = [
    ({**good, "topology": np.full_like(good["topology"], 5)}, "must hold the classes 0, 1, 2, got \\[5\\]"),
    ({**good, "topology": good["topology"] + 0.5}, "must hold the classes 0, 1, 2, got \\[0.5\\]"),
    ({**good, "control": np.full_like(good["control"], np.nan)}, "actions\\['control'\\] must be finite reals"),
    ({**good, "toplogy": good["topology"]}, "got \\['attributes', 'control', 'toplogy', 'topology'\\]"),
    ({**good, "topology": _with(good["topology"], (1, 3), 5)}, "classes 0, 1, 2, got \\[5\\]"),  # one bad entry
    ({**good, "control": _with(good["control"], (0, 2), np.nan)}, "actions\\['control'\\] must be finite reals"),
    ({**good, "topology": good["topology"].astype(str)}, "classes 0, 1, 2, got dtype <U21"),
  ]
  for actions, message in cases:
    with pytest.raises(ValueError, match=message):
      venv.step(actions)


def test_gym_step_rejects_the_classes_just_outside_the_three(venv):
  """The topology classes are exactly 0, 1, 2: the neighbours -1 and 3 are refused like any other integer."""
  venv.reset(seed=0)
  good = _zero_gym_actions(venv)
  for bad in (-1, 3):
    with pytest.raises(ValueError, match=f"must hold the classes 0, 1, 2, got \\[{bad}\\]"):
      venv.step({**good, "topology": _with(good["topology"], (0, 1), bad)})


def test_rsl_attributes_and_observations():
  env = RslRlVecEnv(CoDesignEnv(TASK, N, "cpu"))
  L, D = env.env.num_limbs, env.env.obs_dim
  assert (env.num_envs, env.num_actions, env.num_obs) == (N, L * 7, L * D)
  assert env.max_episode_length == DESIGN_STEPS + 1000 and env.device == torch.device("cpu")
  assert env.episode_length_buf.dtype == torch.int64 and (env.episode_length_buf == 0).all()
  assert env.cfg.name == TASK
  obs, extras = env.get_observations()
  assert obs.shape == (N, L * D) and obs.dtype == torch.float32
  groups = extras["observations"]
  assert set(groups) == {"policy", *OBS_KEYS} and groups["policy"] is obs
  torch.testing.assert_close(obs, env.env.obs.limb_obs.reshape(N, -1))
  assert groups["limb_valid"].dtype == torch.bool and groups["stage"].shape == (N,)
  assert groups["limb_valid"].shape == groups["limb_index"].shape == (N, L)
  kept, kept_valid = obs.clone(), groups["limb_valid"].clone()
  with torch.inference_mode():  # as rsl_rl's rollout
    step_obs, rewards, dones, step_extras = env.step(torch.zeros(N, env.num_actions))
  torch.testing.assert_close(obs, kept)  # the returned tensors are not the env's in-place buffers
  assert torch.equal(groups["limb_valid"], kept_valid)
  assert step_obs.shape == (N, L * D) and rewards.shape == (N,) and rewards.dtype == torch.float32
  assert dones.dtype == torch.int64 and dones.shape == (N,) and not dones.any()
  assert step_extras["time_outs"].dtype == torch.bool and not step_extras["time_outs"].any()
  assert env.get_observations()[0] is step_obs
  assert (env.episode_length_buf == 1).all()


def test_rsl_action_columns_drive_the_env():
  """The flat layout reaches the env as the EnvActions it encodes: same obs and rewards as the raw env."""
  rsl = RslRlVecEnv(CoDesignEnv(TASK, N, "cpu", seed=5))
  raw = CoDesignEnv(TASK, N, "cpu", seed=5)
  raw.reset()
  L = raw.num_limbs
  start_limbs = rsl.get_observations()[1]["observations"]["limb_valid"].sum(1)
  gen = torch.Generator().manual_seed(0)
  for t in range(DESIGN_STEPS + 2):
    actions = EnvActions(
      topology=torch.ones(N, L, dtype=torch.int64),  # add a child to every limb
      attributes=0.3 * torch.randn(N, L, 5, generator=gen),
      control=torch.rand(N, L, generator=gen) * 2 - 1,
    )
    flat = env_actions_to_flat(actions)
    assert flat.shape == (N, L * 7) and (flat.view(N, L, 7)[..., 6] == 1.0).all()
    obs, rewards, dones, extras = rsl.step(flat)
    raw_obs, raw_rewards, *_ = raw.step(actions)
    torch.testing.assert_close(obs, raw_obs.limb_obs.reshape(N, -1))
    torch.testing.assert_close(rewards, raw_rewards)
    assert torch.equal(extras["observations"]["limb_valid"], raw_obs.limb_valid)
    if t == 0:  # the topology column of 1.0 added limbs in the design stage
      assert (extras["observations"]["limb_valid"].sum(1) > start_limbs).all()
  assert (extras["observations"]["stage"] == 2).all()


def test_rsl_step_checks_the_rows_of_the_flat_layout():
  """A flat action batch with one row too many is refused by the adapter, which names its own layout
  [N, L * 7] = [2, 98] (cheetah, L = 14), before it reaches the env."""
  rsl = RslRlVecEnv(CoDesignEnv(TASK, N, "cpu"))
  assert rsl.num_actions == 98
  with pytest.raises(ValueError, match=r"actions must have shape \[2, 98\], got \[3, 98\]"):
    rsl.step(torch.zeros(N + 1, rsl.num_actions))


def test_rsl_returned_observations_are_not_the_env_buffers():
  """rsl_rl keeps the tensors it gets across steps: a step that changes the observation (every limb adds a child) must
  leave the previously returned obs and groups as they were."""
  env = RslRlVecEnv(CoDesignEnv("cheetah", 2))
  obs, extras = env.get_observations()
  kept_obs, kept_valid = obs.clone(), extras["observations"]["limb_valid"].clone()
  grow = torch.zeros(2, env.num_limbs, 7)
  grow[..., 6] = 1.0
  new_obs, *_ = env.step(grow.flatten(1))
  assert not torch.equal(new_obs, kept_obs)  # the step did change the observation
  assert torch.equal(obs, kept_obs) and torch.equal(extras["observations"]["limb_valid"], kept_valid)


def test_rsl_termination_dones():
  env = RslRlVecEnv(CoDesignEnv(TASK, N, "cpu"))
  actions = torch.zeros(N, env.num_actions)
  with torch.inference_mode():
    for t in range(1, MAX_STEPS + 1):
      obs, rewards, dones, extras = env.step(actions)
      if dones.any():
        steps = t
        break
    else:
      pytest.fail(f"no cheetah world terminated within {MAX_STEPS} zero-control steps")
  done = dones.bool()
  assert dones.dtype == torch.int64 and set(dones.tolist()) <= {0, 1}
  assert not extras["time_outs"].any()  # a termination, not a time-out
  assert set(extras) == {"observations", "time_outs"}  # no per-step "log" means (see the class docstring)
  assert (env.episode_length_buf[done] == 0).all() and (env.episode_length_buf[~done] == steps).all()
  assert (extras["observations"]["stage"][done] == 0).all()
  with torch.inference_mode():
    for _ in range(3):
      _, _, dones, extras = env.step(actions)
      assert not dones[done].any()  # the reset worlds are back in the design stage


def test_rsl_truncation_is_a_time_out():
  env = RslRlVecEnv(CoDesignEnv(_cheetah(max_control_steps=3), N, "cpu"))
  assert env.max_episode_length == DESIGN_STEPS + 3
  actions = torch.zeros(N, env.num_actions)
  for _ in range(DESIGN_STEPS + 2):
    _, _, dones, extras = env.step(actions)
    assert not dones.any() and not extras["time_outs"].any()
  _, _, dones, extras = env.step(actions)
  assert (dones == 1).all() and extras["time_outs"].all()
  assert (env.episode_length_buf == 0).all()
