"""The vectorised co-design env: golden observations, rewards, terminations, resets, parity."""

import math
import subprocess
import sys

import mujoco
import mujoco_warp as mjw
import numpy as np
import pytest
import torch
import warp as wp
from gecode_warp.kernels.env_terms import lift_bisect, lift_candidate, make_ground_contact_kernel

import gecode_warp
from gecode_warp import TASK_NAMES, DesignSpace, get_task
from gecode_warp.env import _LIFT_PASSES, CoDesignEnv, EnvActions
from gecode_warp.export import export_mjcf
from gecode_warp.tasks import paper_variant


def zeros(env, topology=None, attributes=None, control=None):
  n, L = env.num_worlds, env.num_limbs
  return EnvActions(
    topology=torch.zeros(n, L, dtype=torch.int64) if topology is None else topology,
    attributes=torch.zeros(n, L, 5) if attributes is None else attributes,
    control=torch.zeros(n, L) if control is None else control,
  )


def to_control(env, actions=None):
  """Run the 6 design steps (no-ops unless given); returns the first control observation."""
  for _ in range(6):
    obs, *_ = env.step(actions or zeros(env))
  assert (obs.stage == 2).all()
  return obs


def test_package_exports_the_env_lazily():
  """`gecode_warp.CoDesignEnv` is the env class, and importing the package alone does not load mujoco_warp."""
  code = (
    "import sys, gecode_warp; loaded = 'gecode_warp.env' in sys.modules or 'mujoco_warp' in sys.modules; "
    "from gecode_warp import CoDesignEnv, EnvActions, EnvObs; import gecode_warp.env as env; "
    "print(loaded, CoDesignEnv is env.CoDesignEnv, EnvActions is env.EnvActions, EnvObs is env.EnvObs)"
  )
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
  assert out == ["False", "True", "True", "True"]
  with pytest.raises(AttributeError, match="no attribute 'Env'"):
    gecode_warp.Env  # noqa: B018


GOLDEN_ROOT = {
  "crawler": [1, 0, 0, 0, 0.4, 1] + [0] * 12 + [0, 0, 0, 0],
  "cheetah": [1, 0, 0, 0, 0, 1.25, 0, 0, 0, 0, -0.261980, 0, -0.128188, -0.128188],
  "walker-hard": [1, 0, 0, 0, 0, 1.25, 0, 0, 0, 0, -0.261980, 0, -0.128188, -0.128188],
}
GOLDEN_LEG = {
  "crawler": [0, 1, 0, 0] + [0] * 13 + [0.590334, 0.590334, -0.204539, 0.281966, -1],
  "cheetah": [0, 1, 0, 0, 0, 0, 0, 0, 0, 0, -0.712867, -0.033522, -0.128188, -1],
  "walker-hard": [0, 1, 0, 0, 0, 0, 0, 0, 0, 0, -0.712867, -0.033522, -0.128188, -1],
}


@pytest.mark.parametrize("name", sorted(GOLDEN_ROOT))
def test_golden_reset_observations(name):
  env = CoDesignEnv(name, 2)
  obs = env.reset()
  torch.testing.assert_close(obs.limb_obs[:, 0], torch.tensor(GOLDEN_ROOT[name]).expand(2, -1), atol=1e-6, rtol=0)
  torch.testing.assert_close(obs.limb_obs[:, 1], torch.tensor(GOLDEN_LEG[name]).expand(2, -1), atol=1e-6, rtol=0)
  n0 = len(get_task(name).initial)
  assert obs.limb_valid.sum(1).tolist() == [n0, n0]
  assert obs.limb_index[0, :n0].tolist() == list(range(n0))
  assert (obs.limb_obs[:, n0:] == 0).all() and (obs.stage == 0).all()
  # topology-step observations show the 3D root at z = 0 (no lift), the planar torso at its z of 1.25 [6.4]
  obs, *_ = env.step(zeros(env))
  md = env.spec.max_depth
  assert obs.limb_obs[0, 0, md].item() == 0.0 if env.spec.family == "3d" else obs.limb_obs[0, 0, md + 1].item() == 1.25


PUSHER_ROOT_RESET = [1, 0, 0, 0] + [0.4, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0] + [0.0, 0.0, -0.4, 0, 0, 0] + [0] * 5


def test_pusher_design_stage_cube_offset():
  """[6.2], [6.4] Pusher's cube delta is the cube body origin (0, 0, 0) minus the root origin, computed from the
  reference state: (0, 0, -0.4) in the reset observation (root lifted to 0.4), (0, 0, 0) after a topology step. The
  paper's box-centre point (1.2, 0, 1.02) [11] #6 gives (1.2, 0, 0.62) and (1.2, 0, 1.02)."""
  env = CoDesignEnv("pusher", 2)
  obs = env.reset()
  torch.testing.assert_close(
    obs.limb_obs[:, 0], torch.tensor(PUSHER_ROOT_RESET).float().expand(2, -1), atol=1e-6, rtol=0
  )
  cube = slice(env.spec.max_depth + 11, env.spec.max_depth + 14)  # the cube delta of the root block [6.2]
  obs, *_ = env.step(zeros(env))
  assert obs.limb_obs[:, 0, cube].tolist() == [[0.0, 0.0, 0.0]] * 2
  paper = CoDesignEnv(paper_variant(get_task("pusher")), 2)
  obs = paper.reset()
  torch.testing.assert_close(obs.limb_obs[:, 0, cube], torch.tensor([1.2, 0.0, 0.62]).expand(2, -1))
  obs, *_ = paper.step(zeros(paper))
  torch.testing.assert_close(obs.limb_obs[:, 0, cube], torch.tensor([1.2, 0.0, 1.02]).expand(2, -1))


def test_auto_reset_observation_is_the_reset_observation():
  """[2], [6.4] a finished world's next episode starts with the same stage-0 observation as `reset()`: Crawler's root
  row shows the lift z = 0.4 there (and z = 0 after its first topology step), next to a world still in control."""
  env = CoDesignEnv("crawler", 2, seed=4)
  first = env.reset().clone()
  to_control(env)
  env.qpos[1, 2] = 2.5  # world 1 ends by the height bound
  obs, _, terminated, *_ = env.step(zeros(env))
  assert terminated.tolist() == [False, True] and obs.stage.tolist() == [2, 0]
  torch.testing.assert_close(obs.limb_obs[1], first.limb_obs[1], atol=0, rtol=0)
  assert obs.limb_obs[1, 0, 4].item() == pytest.approx(0.4)
  obs, *_ = env.step(zeros(env))
  assert obs.limb_obs[1, 0, 4].item() == 0.0


@pytest.mark.parametrize("name", TASK_NAMES)
def test_observation_layout(name):
  env = CoDesignEnv(name, 2)
  obs = env.reset()
  spec = env.spec
  assert obs.limb_obs.shape == (2, spec.body_limit, spec.obs_dim) and obs.limb_obs.dtype == torch.float32
  assert obs.limb_valid.dtype == torch.bool and obs.limb_index.dtype == torch.int64
  assert obs.limb_depth.shape == (2, spec.body_limit) and obs.stage.shape == (2,)
  assert obs.slot_active.shape == (2, spec.body_limit)
  depth = obs.limb_obs[..., : spec.max_depth]
  assert torch.equal(depth.argmax(-1)[obs.limb_valid], obs.limb_depth[obs.limb_valid])


def test_design_episode_matches_design_functions_and_native_rollout():
  env = CoDesignEnv("cheetah", 3, seed=4)
  env.reset()
  g = torch.Generator().manual_seed(0)
  space = DesignSpace("cheetah")
  state = space.initial(3)
  for step in range(6):
    topo = torch.randint(0, 3, (3, env.num_limbs), generator=g)
    attrs = 0.5 * (2 * torch.rand(3, env.num_limbs, 5, generator=g) - 1)
    if step < 5:
      state = space.apply_topology(state, topo)
    else:
      state = space.apply_attributes(state, attrs)
    obs, reward, *_, info = env.step(zeros(env, topology=topo, attributes=attrs))
    assert (reward == 0).all()
  assert info["design_committed"].all()
  assert torch.equal(env.design.slot_active, state.slot_active)
  torch.testing.assert_close(env.design.latent, state.latent.to(torch.float64), atol=1e-6, rtol=0)
  # the committed body, from its noisy reset, follows its native model in CPU MuJoCo
  sim = env.sim
  natives = [mujoco.MjModel.from_xml_string(export_mjcf(space, state, w)) for w in range(3)]
  datas = []
  for w, native in enumerate(natives):
    data = mujoco.MjData(native)
    for j in range(native.njnt):
      sj = sim.mjm.joint(native.joint(j).name).id
      data.qpos[native.jnt_qposadr[j]] = env.qpos[w, sim.mjm.jnt_qposadr[sj]].item()
      data.qvel[native.jnt_dofadr[j]] = env.qvel[w, sim.mjm.jnt_dofadr[sj]].item()
    datas.append(data)
  slot_of = {n: i for i, n in enumerate(space.tree.names)}
  alive = torch.ones(3, dtype=torch.bool)
  for _ in range(20):
    control = 2 * torch.rand(3, env.num_limbs, generator=g) - 1
    per_slot = space.rows_to_slots(env.design, control)
    *_, info = env.step(zeros(env, control=control))
    alive &= ~info["episode_done"]  # a finished world has been reset: compare the others
    for w, (native, data) in enumerate(zip(natives, datas, strict=True)):
      if not alive[w]:
        continue
      for a in range(native.nu):
        data.ctrl[a] = per_slot[w, slot_of[native.actuator(a).name[: -len("_joint")]]].item()
      for _ in range(env.spec.frame_skip):
        mujoco.mj_step(native, data)
      for j in range(native.njnt):
        sj = sim.mjm.joint(native.joint(j).name).id
        assert abs(data.qpos[native.jnt_qposadr[j]] - env.qpos[w, sim.mjm.jnt_qposadr[sj]].item()) < 2e-4
  assert alive.any()


def test_reward_equals_formula_and_noise_reset():
  env = CoDesignEnv("crawler", 3, seed=1)
  env.reset()
  obs = to_control(env)
  active = env.design.slot_active
  absent = env.sim.qpos_of_slot[~active[0] & (env.sim.qpos_of_slot >= 0)]
  assert (env.qpos[0, absent] == 0).all() and env.qpos[:, 2].eq(0.4).all()
  assert (env.qpos[:, 7:] - env._qpos0[7:]).abs().max() <= 0.1 + 1e-6
  g = torch.Generator().manual_seed(2)
  for _ in range(3):
    control = 3 * torch.randn(3, env.num_limbs, generator=g)  # raw, partly outside [-1, 1]
    x0 = env.qpos[:, 0].clone()
    _, reward, terminated, *_ = env.step(zeros(env, control=control))
    n = obs.limb_valid.sum(1)
    cost = 1e-4 * torch.stack([(control[w, 1 : n[w]] ** 2).sum() / (n[w] - 1) for w in range(3)])
    expected = (env.qpos[:, 0] - x0) / 0.04 - cost
    torch.testing.assert_close(reward, expected, atol=1e-4, rtol=1e-5)
    # the motors saw the clipped commands, and inactive slots' motors none
    assert env.ctrl.abs().max() <= 1.0
    for w in range(3):
      active_motor = active[w, env._act_slots]
      assert (env.ctrl[w, env._act_ids[~active_motor]] == 0).all() and (env.ctrl[w, env._act_ids] != 0).any()


def test_pusher_reward():
  env = CoDesignEnv("pusher", 2, seed=3)
  env.reset()
  to_control(env)
  cube = env._layout.cube_qpos
  before = env.qpos[:, cube : cube + 2].clone()
  _, reward, *_ = env.step(zeros(env))
  after = env.qpos[:, cube : cube + 2]
  root = env.qpos[:, :3]
  gap = torch.linalg.norm(torch.cat([after, torch.zeros(2, 1)], 1) - root, dim=1)
  expected = (after[:, 0] - before[:, 0]) / 0.04 - 0.1 * (after[:, 1] - before[:, 1]).abs() / 0.04 + 1 / (1 + gap)
  torch.testing.assert_close(reward, expected, atol=1e-4, rtol=1e-5)
  assert (reward > 0).all()  # the push-out of the overlapping cube earns reward with zero control


def test_zero_control_cheetah_terminates_by_min_height():
  env = CoDesignEnv("cheetah", 2, seed=5)
  env.reset()
  steps = 0
  while steps < 80:
    _, reward, terminated, truncated, info = env.step(zeros(env))
    steps += 1
    if info["episode_done"].any():
      break
  assert terminated.all() and not truncated.any()
  assert 41 <= steps - 6 <= 43
  assert info["episode_length"].tolist() == [steps, steps]
  assert (info["episode_return"].abs() < 0.5).all()
  assert (info["final_obs"].stage == 2).all() and (info["final_obs"].limb_obs[:, 0, 5] < 0.7).all()
  # auto-reset: a new design episode from the initial design
  assert (env.stage == 0).all() and (env.episode_length == 0).all()
  torch.testing.assert_close(
    env.obs.limb_obs[:, 0], torch.tensor(GOLDEN_ROOT["cheetah"]).expand(2, -1), atol=1e-6, rtol=0
  )


def test_bounds_truncation_and_isolation():
  env = CoDesignEnv("crawler", 4, seed=6)
  env.reset()
  to_control(env)
  env.qpos[1, 2] = 2.5  # above the height bound
  angle = math.radians(75.0)
  env.qpos[2, 3:7] = torch.tensor([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])  # tilt 75 deg
  env.qvel[1:3] = 0.0
  env.control_steps[3] = env.spec.max_control_steps - 1
  env.episode_length[3] = 1005
  _, reward, terminated, truncated, info = env.step(zeros(env))
  assert terminated.tolist() == [False, True, True, False]
  assert truncated.tolist() == [False, False, False, True]
  assert not info["non_finite"].any()  # ended by the task's bounds
  assert info["episode_length"][3].item() == 1006
  assert env.stage.tolist() == [2, 0, 0, 0] and env.control_steps[0].item() == 1


def test_termination_on_the_last_control_step_is_not_a_truncation(cheetah_env):
  """[2], [12.4] an episode whose last allowed control step also meets the termination rule is terminated (its value
  is not bootstrapped), not truncated."""
  env = cheetah_env(2, control_steps=2)
  to_control(env)
  env.step(zeros(env))
  env.qpos[1, 1] = 2.5  # world 1 ends by the height bound on its 2nd (last) control step
  _, _, terminated, truncated, info = env.step(zeros(env))
  assert terminated.tolist() == [False, True] and truncated.tolist() == [True, False]
  assert info["episode_done"].all() and info["episode_length"].tolist() == [8, 8]


def test_non_finite_state_terminates_only_its_world():
  env, twin = CoDesignEnv("walker-regular", 3, seed=7), CoDesignEnv("walker-regular", 3, seed=7)
  for e in (env, twin):
    e.reset()
    to_control(e)
  env.qvel[1, 0] = float("nan")
  twin.qvel[1, 0] = 0.0
  env.qpos[1] = twin.qpos[1]
  _, reward, terminated, _, info = env.step(zeros(env))
  _, reward_twin, *_ = twin.step(zeros(twin))
  assert terminated.tolist() == [False, True, False] and reward[1].item() == 0.0
  assert info["non_finite"].tolist() == [False, True, False]
  for w in (0, 2):
    assert torch.equal(env.qpos[w], twin.qpos[w]) and reward[w] == reward_twin[w]
  assert torch.isfinite(env.qpos).all() and env.stage[1].item() == 0


@pytest.mark.parametrize("task", ["crawler", "swimmer"])
def test_non_finite_control_terminates_only_its_world(task):
  """A NaN motor command cannot be seen on the host without a sync: its world ends like a non-finite state (reward 0),
  also in Swimmer, whose termination rule checks nothing else [8.7]."""
  env, twin = CoDesignEnv(task, 3, seed=7), CoDesignEnv(task, 3, seed=7)
  for e in (env, twin):
    e.reset()
    to_control(e)
  control = torch.full((3, env.num_limbs), 0.3)
  bad = control.clone()
  bad[1, 1] = float("nan")
  _, reward, terminated, _, info = env.step(zeros(env, control=bad))
  _, reward_twin, *_ = twin.step(zeros(twin, control=control))
  assert terminated.tolist() == [False, True, False] and reward[1].item() == 0.0 and info["episode_done"][1]
  assert info["non_finite"].tolist() == [False, True, False]
  assert torch.isfinite(info["episode_return"]).all()
  for w in (0, 2):
    assert torch.equal(env.qpos[w], twin.qpos[w]) and reward[w] == reward_twin[w]


def test_actions_with_autograd_history_leave_the_env_free_of_it():
  env = CoDesignEnv("cheetah", 2)
  env.reset()
  weight = torch.ones((), requires_grad=True)
  for _ in range(8):  # design steps (latents) and control steps
    actions = zeros(env)
    env.step(EnvActions(actions.topology, actions.attributes * weight, actions.control * weight))
  assert not any(v.requires_grad for v in env.state_dict().values() if isinstance(v, torch.Tensor))


def test_stepper_height_observation():
  env = CoDesignEnv("stepper", 2, seed=8)
  obs = env.reset()
  assert obs.limb_obs[0, 0, 4].item() == pytest.approx(0.4)
  obs = to_control(env)
  # on the flat start the height above the terrain equals the absolute height
  torch.testing.assert_close(obs.limb_obs[:, 0, 4], env.qpos[:, 2], atol=1e-5, rtol=0)


def test_terraincrosser_starts_clear_of_the_ground():
  env = CoDesignEnv("terraincrosser", 3, seed=9)
  env.reset()
  attrs = torch.zeros(3, env.num_limbs, 5)
  attrs[:, 0, 1] = -1.0 - env.space.initial_latent[0, 1].item()  # torso offset z -> -0.5
  attrs[:, 1, 1] = -1.0 - env.space.initial_latent[1, 1].item()  # leg offset z -> -0.5: the foot starts 0.3 deep
  to_control(env, zeros(env, attributes=attrs))
  sim = env.sim
  mjw.kinematics(sim.model, sim.data)
  mjw.collision(sim.model, sim.data)
  nacon = int(wp.to_torch(sim.data.nacon)[0])
  kept = (wp.to_torch(sim.data.contact.type)[:nacon] & 1) == 1
  assert not kept.any()
  lift = env.qpos[:, 1] - 1.25
  assert (lift > 0.04).all() and torch.allclose(lift / 0.05, (lift / 0.05).round(), atol=0.2)


def test_terraincrosser_lift_is_the_first_clear_multiple_of_005():
  """[8.5] raise z by 0.05 while a ground contact exists. Torso offset z -0.5 and leg offset z -0.425 put the foot
  bottom at 1.25 - 0.5 - 0.425 - 0.05 = 0.275, 0.225 below the platform top (0.5): 4 raises leave it 0.025 deep, 5
  raises 0.025 clear (the summed margin is 0.001 and the noise +-0.005), so the root rises by 0.25 + noise."""
  env = CoDesignEnv("terraincrosser", 3, seed=9)
  env.reset()
  attrs = torch.zeros(3, env.num_limbs, 5)
  attrs[:, 0, 1] = -1.0 - env.space.initial_latent[0, 1].item()  # torso offset z -> -0.5
  leg_latent = 2 / math.pi * math.asin(2 * -0.425)  # offset bounds [-0.5, 0.5]: n = 2 v, p = (2/pi) asin(n) [5.2]
  attrs[:, 1, 1] = leg_latent - env.space.initial_latent[1, 1].item()
  to_control(env, zeros(env, attributes=attrs))
  lift = env.qpos[:, 1] - 1.25
  assert ((lift - 0.25).abs() <= 0.005 + 1e-5).all(), lift.tolist()


def test_terraincrosser_lift_ends_each_world_at_its_first_clear_raise():
  """Random TerrainCrosser designs: each world's root ends a whole number k of 0.05 m raises above its reset height,
  with no solver contact on the ground there and one (for k > 0) a raise lower, checked by collision passes of their
  own: the bisection's answer is the raise-until-clear rule's [8.5]."""
  n = 12
  env = CoDesignEnv("terraincrosser", n, seed=3)
  env.reset()
  g = torch.Generator().manual_seed(0)
  topology = torch.randint(0, 3, (n, env.num_limbs), generator=g)
  attributes = 2.0 * torch.rand(n, env.num_limbs, 5, generator=g) - 1.0
  for step in range(6):
    obs, *_ = env.step(zeros(env, topology=topology if step < 5 else None, attributes=attributes))
  assert (obs.stage == 2).all()
  root = env._lift_root_z.clone()
  k = ((env.qpos[:, 1] - root) / 0.05).round()
  torch.testing.assert_close(env.qpos[:, 1], root + 0.05 * k, rtol=0, atol=1e-5)
  assert (k >= 0).all() and (k > 0).sum() >= 3 and (k == 0).any(), k.tolist()
  sim = env.sim
  touching = wp.zeros(n, dtype=int, device="cpu")
  every = wp.array(np.ones(n, dtype=np.int32), dtype=int, device="cpu")

  def ground_contact(raises):
    env.qpos[:, 1] = root + 0.05 * raises
    touching.zero_()
    mjw.kinematics(sim.model, sim.data)
    mjw.collision(sim.model, sim.data)
    d = sim.data
    inputs = [d.nacon, d.contact.geom, d.contact.worldid, d.contact.type, every]
    wp.launch(env._ground_kernel, dim=d.naconmax, inputs=inputs, outputs=[touching], device="cpu")
    return torch.as_tensor(touching.numpy()).bool()

  assert not ground_contact(k).any()
  assert ground_contact(k - 1)[k > 0].all()


def test_lift_bisection_finds_the_first_clear_raise_count():
  """Worlds whose ground contact ends at raise counts 0, 1, 5, 64 and 100 (touching at k < target): 7 bisection
  passes over [0, 100] end each masked world's interval at its target, and the last candidate puts its root at
  z0 + target * 0.05; the unmasked world keeps its z."""
  wp.init()  # when this test runs alone, no env has initialised Warp
  targets = np.array([0, 1, 5, 64, 100, 7])
  mask = np.array([1, 1, 1, 1, 1, 0], dtype=np.int32)
  arr = lambda values, dtype=int: wp.array(np.asarray(values), dtype=dtype, device="cpu")  # noqa: E731
  low, high = arr(np.zeros(6, dtype=np.int32)), arr(np.full(6, 100, dtype=np.int32))
  root_z = arr(np.linspace(1.0, 1.5, 6, dtype=np.float32), float)
  qpos = wp.array(np.full((6, 3), 9.0, dtype=np.float32), dtype=float, device="cpu")
  candidate = [arr(mask), root_z, low, high, 0.05]
  for _ in range(_LIFT_PASSES):
    wp.launch(lift_candidate, dim=6, inputs=candidate, outputs=[qpos], device="cpu")
    touching = (qpos.numpy()[:, 1] - root_z.numpy()) / 0.05 < targets - 0.5
    wp.launch(lift_bisect, dim=6, inputs=[arr(mask), arr(touching.astype(np.int32))], outputs=[low, high], device="cpu")
  wp.launch(lift_candidate, dim=6, inputs=candidate, outputs=[qpos], device="cpu")
  assert _LIFT_PASSES == 7
  assert low.numpy()[:5].tolist() == high.numpy()[:5].tolist() == [0, 1, 5, 64, 100]
  np.testing.assert_allclose(qpos.numpy()[:5, 1], root_z.numpy()[:5] + 0.05 * targets[:5], rtol=0, atol=1e-6)
  assert qpos.numpy()[5, 1] == 9.0 and (qpos.numpy()[:, [0, 2]] == 9.0).all()


def test_only_solver_contacts_on_the_ground_flag_a_world_for_lifting():
  """The raise-until-clear loop counts a contact only if it has the solver (CONSTRAINT) bit, touches a ground geom,
  lies below nacon and belongs to a masked world."""
  kernel = make_ground_contact_kernel((0, 1))  # ground geoms 0 and 1
  ints = lambda values: wp.array(values, dtype=int, device="cpu")  # noqa: E731
  touching = ints([0, 0, 0, 0, 0])
  contacts = [  # (world, geoms, type bits)
    (0, (0, 5), 0),  # filtered out: no CONSTRAINT bit
    (1, (6, 1), 1),  # the last ground geom, second slot
    (1, (0, 7), 3),  # world 1 again: counted once
    (2, (5, 6), 1),  # no ground geom
    (3, (0, 4), 1),  # world 3 is not masked
    (4, (1, 5), 1),  # the last ground geom, first slot
    (2, (0, 4), 1),  # past nacon
  ]
  wp.launch(
    kernel,
    dim=len(contacts),
    inputs=[
      ints([6]),
      wp.array([c[1] for c in contacts], dtype=wp.vec2i, device="cpu"),
      ints([c[0] for c in contacts]),
      ints([c[2] for c in contacts]),
      ints([1, 1, 1, 0, 1]),
    ],
    outputs=[touching],
    device="cpu",
  )
  assert touching.numpy().tolist() == [0, 1, 0, 0, 1]


def test_bad_actions_raise():
  env = CoDesignEnv("cheetah", 2)
  env.reset()
  with pytest.raises(ValueError, match=r"actions.control must have shape \[2, 14\]"):
    env.step(zeros(env, control=torch.zeros(2, 3)))
  with pytest.raises(ValueError, match="integer"):
    env.step(zeros(env, topology=torch.zeros(2, 14)))
  with pytest.raises(TypeError):
    env.step(EnvActions(topology=np.zeros((2, 14)), attributes=torch.zeros(2, 14, 5), control=torch.zeros(2, 14)))
  with pytest.raises(TypeError, match="actions must be an EnvActions, got dict"):
    env.step({"topology": torch.zeros(2, 14, dtype=torch.int64)})
  with pytest.raises(ValueError, match="actions.topology must be an integer tensor, got torch.bool"):
    env.step(zeros(env, topology=torch.zeros(2, 14, dtype=torch.bool)))
  with pytest.raises(ValueError, match="actions.control must be a real floating tensor, got torch.int64"):
    env.step(zeros(env, control=torch.zeros(2, 14, dtype=torch.int64)))
  with pytest.raises(
    ValueError, match="step_graph=True replays the step from a CUDA graph: it needs a CUDA device and"
  ):
    CoDesignEnv("crawler", 2, device="cpu", step_graph=True)  # not silently eager


def test_bad_constructor_arguments_raise():
  with pytest.raises(TypeError, match="num_worlds must be an integer, got 2.5"):
    CoDesignEnv("cheetah", 2.5)
  with pytest.raises(TypeError, match="num_worlds must be an integer, got True"):
    CoDesignEnv("cheetah", True)
  with pytest.raises(TypeError, match="seed must be an integer, got '3'"):
    CoDesignEnv("cheetah", 2, seed="3")
  with pytest.raises(TypeError, match="task must be a task name or a TaskSpec, got NoneType"):
    CoDesignEnv(None, 2)
  with pytest.raises(ValueError, match="device must be cpu or cuda"):
    CoDesignEnv("cheetah", 2, device="meta")
  env = CoDesignEnv("cheetah", 2, device="cpu:0", seed=np.int64(3))  # the CPU, however named
  assert env.device == torch.device("cpu")
  env.reset()
  env.step(zeros(env))


def test_load_state_dict_checks_before_it_copies():
  env = CoDesignEnv("cheetah", 2, seed=1)
  env.reset()
  to_control(env)
  before = env.state_dict()
  other = CoDesignEnv(get_task("swimmer"), 2).state_dict()
  with pytest.raises(ValueError, match="not of this env's task spec \\('cheetah'\\)"):
    env.load_state_dict(other)
  from gecode_warp.tasks import paper_variant

  with pytest.raises(ValueError, match="another task or variant"):
    env.load_state_dict(CoDesignEnv(paper_variant(get_task("cheetah")), 2).state_dict())
  fresh = CoDesignEnv("cheetah", 2, seed=2).state_dict()
  wrong = {**fresh, "stage": fresh["stage"].to(torch.int32)}
  with pytest.raises(ValueError, match="env state 'stage' is torch.int32 \\[2\\], this env needs torch.int64"):
    env.load_state_dict(wrong)
  with pytest.raises(KeyError, match="lacks \\['generator'\\]"):
    env.load_state_dict({k: v for k, v in fresh.items() if k != "generator"})
  with pytest.raises(RuntimeError):
    env.load_state_dict({**fresh, "generator": torch.zeros(3, dtype=torch.uint8)})
  with pytest.raises(ValueError, match="env state 'stage' of world 1 is 3, outside \\[0, 2\\]"):
    env.load_state_dict({**fresh, "stage": torch.tensor([0, 3])})
  with pytest.raises(ValueError, match="env state 'control_steps' of world 0 is 1000, outside \\[0, 999\\]"):
    env.load_state_dict({**fresh, "control_steps": torch.tensor([1000, 0])})  # the 1000th control step resets
  inconsistent = [  # counters in range that no episode reaches together (the fresh state: stage 0, all counters 0)
    ({"stage": torch.tensor([0, 1])}, "world 1 has stage 1, topology_steps 0, control_steps 0, episode_length 0"),
    (
      {"control_steps": torch.tensor([3, 0])},
      "world 0 has stage 0, topology_steps 0, control_steps 3, episode_length 0",
    ),
    (
      {"episode_length": torch.tensor([0, 2])},
      "world 1 has stage 0, topology_steps 0, control_steps 0, episode_length 2",
    ),
    (
      {"stage": torch.tensor([2, 0]), "topology_steps": torch.tensor([5, 0]), "episode_length": torch.tensor([5, 0])},
      "world 0 has stage 2, topology_steps 5, control_steps 0, episode_length 5",  # stage 2 counts its attribute step
    ),
  ]
  for changes, message in inconsistent:
    with pytest.raises(ValueError, match=f"{message}, which no episode reaches together"):
      env.load_state_dict({**fresh, **changes})
  consistent = {"stage": torch.tensor([2, 1]), "topology_steps": torch.tensor([5, 5])}
  consistent |= {"control_steps": torch.tensor([4, 0]), "episode_length": torch.tensor([10, 5])}
  env.load_state_dict({**fresh, **consistent})  # stage 2 after 4 control steps, stage 1 before its attribute step
  env.load_state_dict(before)
  orphan = fresh["slot_active"].clone()
  orphan[0, 0] = False
  with pytest.raises(ValueError, match="invalid design in worlds \\[0\\]: root inactive"):
    env.load_state_dict({**fresh, "slot_active": orphan})
  after = env.state_dict()
  assert all(torch.equal(v, after[k]) for k, v in before.items() if isinstance(v, torch.Tensor))


def test_physics_overflow_is_reported_per_world():
  """njmax = 2 cannot hold a crawler's floor contacts: the overflow shows up in info, per world (and not as
  mujoco_warp's kernel prints, a line per world and step), and the default capacity never overflows."""
  seen = {}
  for njmax in (2, None):
    env = CoDesignEnv("crawler", 4, njmax=njmax)
    assert env.sim.model.opt.warn_overflow == 0
    env.reset()
    a = zeros(env, control=torch.ones(env.num_worlds, env.num_limbs))
    flagged = torch.zeros(env.num_worlds, dtype=torch.bool)
    for _ in range(30):
      _, _, _, _, info = env.step(a)
      assert info["physics_overflow"].shape == (4,) and info["physics_overflow"].dtype == torch.int32
      flagged |= info["physics_overflow"] != 0
    seen[njmax] = flagged
  assert seen[2].all()
  assert not seen[None].any()


def test_physics_overflow_is_cleared_for_a_new_episode():
  """info["physics_overflow"] is the bitmask of the world's own episode: after a world ends and auto-resets, its next
  (design) steps report 0 while a world still in control keeps its flags (njmax = 2 overflows on floor contacts)."""
  env = CoDesignEnv("crawler", 2, njmax=2)
  env.reset()
  a = zeros(env, control=torch.ones(2, env.num_limbs))
  for _ in range(30):
    *_, info = env.step(a)
    if (info["physics_overflow"] != 0).all() and (env.stage == 2).all():
      break
  assert (info["physics_overflow"] != 0).all()
  env.qpos[1, 2] = 2.5  # world 1 ends by the height bound
  _, _, terminated, *_ = env.step(a)
  assert terminated.tolist() == [False, True]
  *_, info = env.step(a)
  assert env.stage.tolist() == [2, 0] and info["physics_overflow"][0] != 0 and info["physics_overflow"][1] == 0
