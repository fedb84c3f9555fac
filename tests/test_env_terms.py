"""Observation rows, terminations, reset noise and episode bookkeeping of the env, against the spec's numbers.

What this pins (`shared/spec/benchmark.md`; every expected value is recomputed here from the state and the spec):
* [6.2] the simulator block of every row after a control step, per family (3D, Pusher, planar, TerrainCrosser,
  Swimmer): which qpos/qvel coordinate goes in which column (joints found by name, [4.4]: body name + "_joint"),
  the (w, x, y, z) quaternion, Pusher's cube-origin-minus-root-origin delta, velocity clipping at +-10, and
  TerrainCrosser's trunc-based phase phi = x/3.2 - trunc(x/3.2); Stepper's column 4 is the height above the stairs
  of [9.2], not the absolute z.
* [8] terminations on the post-step state: planar z outside (0.7, 2.0) and |theta| >= the pitch bound (both signs);
  3D tilt = arccos(R_zz), R_zz = 1 - 2(qx^2 + qy^2), so a pure yaw never terminates. The reward kernel, launched on
  hand-made states, ends an episode exactly on each bound (alive only while every inequality holds strictly), and
  Stepper's code and paper variants differ at exactly 90 degrees of tilt and above the stairs [11] #2.
* [8.7] Swimmer's control cost, 1e-4 times the mean squared command of the non-root actuators; [9.2] the ray
  height and its snap of tiny negatives to 0.
* [6.1], [6.4] the depth one-hot reaches the deepest level; the attribute step's observation (stage 1) shows the
  rebuilt body at its reference configuration.
* [8.1] Crawler's execution reset: U(-0.1, 0.1) on every active qpos (quaternion included) and qvel coordinate, then
  root z := 0.4; absent limbs' coordinates stay 0.
* [2] the running episode return of a world is its own sum of rewards, whatever other worlds do; design-stage worlds
  are held at rest (zero velocity).
* [7.3] Swimmer's medium: density 4000, viscosity 0.1 (timestep 0.01, RK4).
"""

import math

import numpy as np
import pytest
import torch
import warp as wp
from gecode_warp.kernels.env_terms import RootLayout, height_from_rays, make_reward_kernel
from test_env import to_control, zeros

from gecode_warp.env import CoDesignEnv
from gecode_warp.tasks import TaskSpec, get_task, paper_variant

VEL_CLIP = 10.0  # [6.2]
K = {"crawler": 13, "pusher": 17, "cheetah": 5, "terraincrosser": 6, "swimmer": 4}  # k of [6.2]
PITCH_BOUND_DEG = {"cheetah": 20.0, "walker-regular": 60.0}  # [8.6], [8.9]
HEIGHT_BOUNDS = (0.7, 2.0)  # Cheetah, Walker-*: alive iff 0.7 < z < 2.0 [8.6], [8.9]
_WORLDS = {"crawler": 4, "pusher": 2, "cheetah": 4, "walker-regular": 4, "terraincrosser": 3, "swimmer": 2}


@pytest.fixture(scope="module")
def envs():
  """`envs(task)`: one env per task for this module (4 worlds at most); tests reset it before use."""
  cache = {}

  def get(task):
    if task not in cache:
      cache[task] = CoDesignEnv(task, _WORLDS.get(task, 2), seed=11)
    return cache[task]

  return get


def _grown_to_control(env, adds=1):
  """Reset, let every body try to add a child in the first `adds` topology steps, then no-ops to control."""
  env.reset()
  grow = torch.ones(env.num_worlds, env.num_limbs, dtype=torch.int64)
  for step in range(6):
    obs, *_ = env.step(zeros(env, topology=grow if step < adds else None))
  assert (obs.stage == 2).all()
  return obs


def _adr(mjm, joint):
  j = mjm.joint(joint).id
  return int(mjm.jnt_qposadr[j]), int(mjm.jnt_dofadr[j])


def _clip(v):
  return max(-VEL_CLIP, min(VEL_CLIP, v))


def _expected_block(env, name, w):
  """The [6.2] simulator block of body `name` in world `w`, from the env's qpos/qvel (float64)."""
  task, mjm = env.spec.name, env.sim.mjm
  q, v = env.qpos[w].double().tolist(), env.qvel[w].double().tolist()
  k = K[task]
  if name != "0":  # a limb: its own hinge [4.4]
    qa, da = _adr(mjm, name + "_joint")
    hinge_q, hinge_v = q[qa], _clip(v[da])
  if task in ("crawler", "pusher"):
    if name != "0":
      return [0.0] * (k - 2) + [hinge_q, hinge_v]
    qa, da = _adr(mjm, "root")
    row = [q[qa + 2], *q[qa + 3 : qa + 7], *(_clip(x) for x in v[da : da + 6])]  # z, (w, x, y, z), v, omega
    if task == "pusher":  # cube body origin (q_cx, q_cy, 0) minus the root frame origin [6.2], [9.3]
      cx, cy = q[mjm.nq - 2], q[mjm.nq - 1]
      row += [cx - q[qa], cy - q[qa + 1], 0.0 - q[qa + 2]]
    return row + [0.0] * (k - len(row))
  if task == "swimmer":
    if name != "0":
      return [hinge_q, hinge_v, 0.0, 0.0]
    (x, dx), (y, dy), (psi, dpsi) = (_adr(mjm, j) for j in ("slider1", "slider2", "rot"))
    return [q[psi], _clip(v[dpsi]), _clip(v[dy]), _clip(v[dx])]
  (x, dx), (z, dz), (th, dth) = (_adr(mjm, j) for j in ("rootx", "rootz", "rooty"))
  phase = []
  if task == "terraincrosser":
    u = q[x] / 3.2
    phase = [u - math.trunc(u)]
  if name != "0":
    return phase + [hinge_q, 0.0, hinge_v, 0.0, 0.0]
  return phase + [q[th], q[z], _clip(v[dth]), _clip(v[dz]), _clip(v[dx])]


@pytest.mark.parametrize("task", sorted(K))
def test_control_rows_equal_the_spec_formula(envs, task):
  """After a control step (grown designs) every valid row holds its depth one-hot and the [6.2] block of its own
  body's state, with velocities clipped to +-10; padded rows are 0."""
  env = envs(task)
  _grown_to_control(env)
  mjm, md, k = env.sim.mjm, env.spec.max_depth, K[task]
  assert env.spec.sim_obs_dim == k
  if task == "pusher":  # the cube's 2 slides come last in qpos and qvel [9.3]
    assert _adr(mjm, "cube_x") == (mjm.nq - 2, mjm.nv - 2) and _adr(mjm, "cube_y") == (mjm.nq - 1, mjm.nv - 1)
  # root speeds beyond the clip, of both signs; 3D robots sideways and backwards, in the air and clear of Pusher's
  # cube. (Swimmer's medium stops any such speed within a step, or blows up under it: its speeds stay as reset.)
  clipped = env.spec.family != "swimmer"
  fast = (1, 0) if env.spec.family == "3d" else (0, 0)
  if clipped:
    env.qvel[0, fast[0]], env.qvel[1, fast[1]] = 30.0, -30.0
  if env.spec.family == "3d":
    env.qvel[0, 5] = 25.0  # yaw rate
    env.qpos[:, 0] -= 1.5
    env.qpos[:, 2] = 1.0
  g = torch.Generator().manual_seed(0)
  control = 2 * torch.rand(env.num_worlds, env.num_limbs, generator=g) - 1
  obs, _, terminated, *_ = env.step(zeros(env, control=control))
  assert not terminated.any() and (obs.stage == 2).all()
  if clipped:  # the clip is exercised
    assert env.qvel[0, fast[0]] > VEL_CLIP and env.qvel[1, fast[1]] < -VEL_CLIP
  names = env.space.tree.names
  for w in range(env.num_worlds):
    n = int(obs.limb_valid[w].sum())
    assert n > len(env.spec.initial)  # grown designs: rows beyond the initial bodies are checked too
    for r in range(n):
      name = names[int(obs.slot_of_row[w, r])]
      row = obs.limb_obs[w, r]
      assert int(row[:md].argmax()) == (0 if name == "0" else len(name)) and float(row[:md].sum()) == 1.0
      expected = torch.tensor(_expected_block(env, name, w), dtype=torch.float32)
      torch.testing.assert_close(row[md : md + k], expected, atol=2e-6, rtol=0, msg=f"{task} world {w} row {r}")
    assert (obs.limb_obs[w, n:] == 0).all()


def test_terraincrosser_phase_truncates_toward_zero(envs):
  """phi = x/3.2 - trunc(x/3.2) on every row [6.2]: negative for x < 0 (x = -0.5 -> -0.15625, floor would give
  0.84375)."""
  env = envs("terraincrosser")
  env.reset()
  to_control(env)
  xs = [-0.5, 4.0, -4.0]  # platforms 5, 6 and 4 [9.1]
  for w, x in enumerate(xs):
    env.qpos[w, 0] = x
  obs, _, terminated, *_ = env.step(zeros(env))
  assert not terminated.any()
  md = env.spec.max_depth
  for w, (x, phi) in enumerate(zip(xs, (-0.15625, 0.25, -0.25), strict=True)):
    assert abs(env.qpos[w, 0].item() - x) < 1e-3
    n = int(obs.limb_valid[w].sum())
    assert obs.limb_obs[w, :n, md].tolist() == pytest.approx([phi] * n, abs=1e-3)
    u = env.qpos[w, 0].item() / 3.2
    assert obs.limb_obs[w, :n, md].tolist() == pytest.approx([u - math.trunc(u)] * n, abs=1e-6)


def test_stepper_height_is_above_the_stairs(envs):
  """Stepper's root column 4 is z minus the stairs below [6.2], [9.2]: tread level L = floor(c/10) at
  z = -0.005 + 0.4 L, column c at x = 0.5 + c * 102/511; x = 3.0 is on level 1 (0.395), x = 4.5 on level 2 (0.795)."""
  env = envs("stepper")
  env.reset()
  to_control(env)
  delta = 102 / 511
  grounds = []
  for w, (x, z) in enumerate(((3.0, 1.0), (4.5, 1.5))):
    c = math.floor((x - 0.5) / delta)
    assert c // 10 == (c + 1) // 10  # x lies on a tread (both neighbouring columns have one level)
    grounds.append(-0.005 + 0.4 * (c // 10))
    env.qpos[w, 0], env.qpos[w, 2] = x, z
  assert grounds == pytest.approx([0.395, 0.795])
  env.qvel.zero_()
  obs, _, terminated, *_ = env.step(zeros(env))
  assert not terminated.any()
  expected = env.qpos[:, 2] - torch.tensor(grounds)
  assert expected.tolist() == pytest.approx([0.605, 0.705], abs=2e-3)
  torch.testing.assert_close(obs.limb_obs[:, 0, 4], expected, atol=1e-4, rtol=0)


@pytest.mark.parametrize("task", sorted(PITCH_BOUND_DEG))
def test_planar_height_bounds(envs, task):
  """Planar episodes end when z >= 2.0 (post-step) and go on just below it [8.6], [8.9]."""
  env = envs(task)
  env.reset()
  to_control(env)
  env.qpos[1:, 1] = torch.tensor([2.5, 1.9, 2.1])
  env.qvel.zero_()
  _, _, terminated, *_ = env.step(zeros(env))
  assert (env.qpos[[0, 2], 1] > HEIGHT_BOUNDS[0]).all() and (env.qpos[[0, 2], 1] < HEIGHT_BOUNDS[1]).all()
  assert terminated.tolist() == [False, True, False, True]


@pytest.mark.parametrize("task", sorted(PITCH_BOUND_DEG))
def test_planar_pitch_bound_has_both_signs(envs, task):
  """|theta| >= the pitch bound ends the episode, for a forward and a backward pitch alike [8.6], [8.9]."""
  env = envs(task)
  env.reset()
  to_control(env)
  bound = math.radians(PITCH_BOUND_DEG[task])
  env.qpos[:, 2] = torch.tensor([bound + 0.1, -(bound + 0.1), bound - 0.1, -(bound - 0.1)])
  env.qvel.zero_()
  _, _, terminated, *_ = env.step(zeros(env))
  assert terminated.tolist() == [True, True, False, False]


def _quat(angle_deg, axis):
  a = math.radians(angle_deg) / 2
  norm = math.sqrt(sum(c * c for c in axis))
  return [math.cos(a)] + [math.sin(a) * c / norm for c in axis]


def test_crawler_tilt_ignores_yaw(envs):
  """Tilt = arccos(1 - 2(qx^2 + qy^2)) [8]: yaws of 90 and 180 degrees keep the episode alive, a 70-degree tilt about
  y ends it and a 50-degree tilt about (1, 1, 0) does not (bound 60 degrees [8.1])."""
  env = envs("crawler")
  env.reset()
  to_control(env)
  quats = [_quat(90, (0, 0, 1)), _quat(180, (0, 0, 1)), _quat(70, (0, 1, 0)), _quat(50, (1, 1, 0))]
  env.qpos[:, 3:7] = torch.tensor(quats)
  env.qpos[:, 2] = 1.0  # in the air, clear of the floor
  env.qvel.zero_()
  _, _, terminated, _, info = env.step(zeros(env))
  md = env.spec.max_depth  # the post-step quaternion, before the auto-reset
  qw, qx, qy, qz = info["final_obs"].limb_obs[:, 0, md + 1 : md + 5].double().unbind(1)
  tilt = torch.rad2deg(torch.acos(1 - 2 * (qx**2 + qy**2) / (qw**2 + qx**2 + qy**2 + qz**2)))
  assert tilt.tolist() == pytest.approx([0, 0, 70, 50], abs=3)
  assert terminated.tolist() == [False, False, True, False]


def test_crawler_reset_noise_is_uniform_01():
  """Crawler's execution reset [8.1]: qpos0 + U(-0.1, 0.1) on every active coordinate (quaternion included, not
  re-normalised), qvel U(-0.1, 0.1), root z := 0.4; absent limbs' coordinates stay 0."""
  env = CoDesignEnv("crawler", 16, seed=3)
  env.reset()
  obs = to_control(env)
  mjm, names = env.sim.mjm, env.space.tree.names
  qpos, qvel = env.qpos.double(), env.qvel.double()
  assert (env.qpos[:, 2] == 0.4).all()
  q_noise = [qpos[:, [0, 1]], qpos[:, 3:7] - torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)]
  v_noise = [qvel[:, :6]]
  for w in range(env.num_worlds):
    bodies = {names[int(s)] for s in obs.slot_of_row[w, obs.limb_valid[w]]}
    assert len(bodies) == 5
    for name in names[1:]:
      qa, da = _adr(mjm, name + "_joint")
      if name in bodies:
        q_noise.append(qpos[w, qa : qa + 1] - float(mjm.qpos0[qa]))
        v_noise.append(qvel[w, da : da + 1])
      else:
        assert qpos[w, qa] == 0 and qvel[w, da] == 0
  for noise in (torch.cat([t.flatten() for t in q_noise]), torch.cat([t.flatten() for t in v_noise])):
    assert noise.abs().max() <= 0.1 + 1e-6
    assert noise.abs().max() > 0.05  # P(max <= 0.05) = 2^-160 or less for U(-0.1, 0.1)
    assert abs(noise.mean()) < 0.015 and 0.1 / math.sqrt(3) * 0.85 < noise.std() < 0.1 / math.sqrt(3) * 1.15
  hinges = torch.cat([t.flatten() for t in q_noise[2:]])
  assert hinges.abs().max() > 0.05 and hinges.abs().max() <= 0.1 + 1e-6


def test_episode_return_is_per_world(envs):
  """info["episode_return"] is each world's own running sum of rewards (0 in design steps) [2]: a world that ends
  and auto-resets does not touch the others' sums."""
  env = envs("cheetah")
  env.reset()
  totals = torch.zeros(env.num_worlds, dtype=torch.float64)
  for _ in range(6):
    _, reward, *_, info = env.step(zeros(env))
    assert (reward == 0).all() and (info["episode_return"] == 0).all()
  env.qvel[:, 0] = 2.0  # every world moves forward: rewards of about 2 per step
  for _ in range(3):
    _, reward, terminated, _, info = env.step(zeros(env))
    assert not terminated.any()
    totals += reward.double()
    torch.testing.assert_close(info["episode_return"].double(), totals, atol=1e-4, rtol=1e-5)
  assert (totals > 3).all()
  env.qpos[1, 1] = 2.5  # world 1 ends by the height bound
  _, reward, terminated, _, info = env.step(zeros(env))
  totals += reward.double()
  assert terminated.tolist() == [False, True, False, False] and info["episode_done"].tolist() == terminated.tolist()
  torch.testing.assert_close(info["episode_return"].double(), totals, atol=1e-4, rtol=1e-5)
  assert info["episode_length"].tolist() == [10, 10, 10, 10]
  totals[1] = 0.0  # its new design episode
  for _ in range(2):
    _, reward, terminated, _, info = env.step(zeros(env))
    assert not terminated.any() and reward[1] == 0
    totals += reward.double()
    torch.testing.assert_close(info["episode_return"].double(), totals, atol=1e-4, rtol=1e-5)
  assert info["episode_length"].tolist() == [12, 2, 12, 12]


def test_design_stage_worlds_are_held_at_rest(envs):
  """Worlds in a design stage have zero velocity after every design step, next to worlds in control."""
  env = envs("cheetah")
  env.reset()
  for _ in range(5):
    env.step(zeros(env))
    assert (env.stage <= 1).all() and (env.qvel == 0).all()
  env.step(zeros(env))  # the attribute step
  assert (env.stage == 2).all()
  env.qpos[0, 1] = 2.5  # world 0 ends and starts designing while the others run
  _, _, terminated, *_ = env.step(zeros(env))
  assert terminated.tolist() == [True, False, False, False]
  for _ in range(2):
    env.step(zeros(env))
    assert env.stage.tolist() == [0, 2, 2, 2]
    assert (env.qvel[0] == 0).all() and (env.qvel[1:] != 0).any()


def test_swimmer_medium(envs):
  """Swimmer's options [7.3]: fluid density 4000 and viscosity 0.1, timestep 0.01, RK4, default inertia-box model."""
  env = envs("swimmer")
  opt = env.sim.mjm.opt
  assert opt.density == 4000.0 and opt.viscosity == pytest.approx(0.1, rel=1e-12)
  assert opt.timestep == pytest.approx(0.01, rel=1e-12) and opt.integrator == 1  # mjINT_RK4
  assert (env.sim.mjm.geom_fluid[:, 0] == 0).all()  # no ellipsoid fluid model on any geom
  wopt = env.sim.model.opt  # the model the worlds step
  assert wopt.density.numpy().tolist() == [4000.0]
  assert wopt.viscosity.numpy().tolist() == pytest.approx([0.1], rel=1e-6)


def _reward_kernel_run(task, qpos, h_ground=None, action=None, num_limbs=None, x_before=None):
  """Launch the task's reward/termination kernel on hand-made post-step states (N worlds, control stage)."""
  spec = task if isinstance(task, TaskSpec) else get_task(task)
  qpos = np.asarray(qpos, np.float32)
  n = qpos.shape[0]
  f32 = lambda a: wp.array(np.asarray(a, np.float32), dtype=float, device="cpu")  # noqa: E731
  i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=int, device="cpu")  # noqa: E731
  action = np.zeros((n, 3), np.float32) if action is None else np.asarray(action, np.float32)
  reward, terminated = wp.zeros(n, dtype=float, device="cpu"), wp.zeros(n, dtype=int, device="cpu")
  wp.launch(
    make_reward_kernel(spec, RootLayout()),
    dim=n,
    inputs=[
      i32(np.ones(n)),
      f32(qpos[:, 0] if x_before is None else x_before),
      f32(np.zeros((n, 2))),
      f32(qpos),
      f32(np.zeros((n, qpos.shape[1]))),
      f32(np.zeros((n, qpos.shape[1]))),
      f32(np.zeros(n) if h_ground is None else h_ground),
      f32(action),
      i32(np.full(n, action.shape[1]) if num_limbs is None else num_limbs),
    ],
    outputs=[reward, terminated],
    device="cpu",
  )
  return reward.numpy(), terminated.numpy()


def test_planar_bounds_are_strict_at_their_exact_values():
  """[8] alive only while every inequality holds strictly: Cheetah alive iff 0.7 < z < 2.0 and |theta| < 20 deg, so
  z = 0.7, z = 2.0 and theta = +-20 deg (exactly) all terminate; just inside each bound does not."""
  bound = math.radians(20.0)
  rows = [  # x, z, theta, hinge
    (0.0, 0.7, 0.0, 0.0),
    (0.0, 0.701, 0.0, 0.0),
    (0.0, 2.0, 0.0, 0.0),
    (0.0, 1.999, 0.0, 0.0),
    (0.0, 1.25, bound, 0.0),
    (0.0, 1.25, -bound, 0.0),
    (0.0, 1.25, bound - 1e-3, 0.0),
    (0.0, 1.25, -(bound - 1e-3), 0.0),
  ]
  _, terminated = _reward_kernel_run("cheetah", rows)
  assert terminated.tolist() == [1, 0, 1, 0, 1, 1, 0, 0]


def test_3d_height_bounds_are_strict_at_their_exact_values():
  """[8.1] Crawler alive iff 0 < z < 2.0: z = 0 and z = 2.0 exactly terminate, z = 0.001 and 1.999 do not."""
  rows = [[0.0, 0.0, z, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0] for z in (0.0, 0.001, 2.0, 1.999)]
  _, terminated = _reward_kernel_run("crawler", rows)
  assert terminated.tolist() == [1, 0, 1, 0]


def test_stepper_tilt_of_exactly_90_degrees_code_and_paper():
  """[11] #2: Stepper's code ends at tilt >= 90 deg, the paper at tilt > 90 deg and at a height above the local
  ground outside (0, 2). The quaternion (1, 1, 0, 0) (not normalised) is a tilt of exactly 90 deg:
  R_zz = 1 - 2 (1 + 0) / 2 = 0 for the normalised quaternion [8]."""
  tilted = [0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
  upright_high = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
  rows = [tilted, upright_high, upright_high]
  h_ground = [1.0, 2.5, 0.5]  # height above the stairs; the absolute z of every row is 1.0
  _, code = _reward_kernel_run("stepper", rows, h_ground=h_ground)
  _, paper = _reward_kernel_run(paper_variant(get_task("stepper")), rows, h_ground=h_ground)
  assert code.tolist() == [1, 0, 0]  # no upper bound in the code
  assert paper.tolist() == [0, 1, 0]  # exactly 90 deg is alive; 2.5 above the ground is not


def test_swimmer_reward_has_the_control_cost():
  """[8.7] Swimmer: r = dx/dt - 1e-4 * mean over the N - 1 actuators of a^2 (raw actions), dt = 0.04. With dx = 0.02
  and actions (root 5.0, 1.0, -3.0) on 3 bodies: 0.02 / 0.04 - 1e-4 * (1 + 9) / 2 = 0.5 - 0.0005 = 0.4995."""
  rows = [[0.02, 0.0, 0.0, 0.0, 0.0]]
  reward, terminated = _reward_kernel_run("swimmer", rows, action=[[5.0, 1.0, -3.0]], x_before=[0.0])
  assert terminated.tolist() == [0]
  assert reward[0] == pytest.approx(0.4995, abs=1e-6)


def test_ray_heights_snap_only_tiny_negatives():
  """[9.2] height = ray distance - 10 (the ray starts 10 m above the root); 0 when nothing is hit (distance -1);
  values in (-1e-6, 0) are set to 0, -1.9e-6 is kept."""
  ulp = np.float32(10.0) - np.nextafter(np.float32(10.0), np.float32(0.0))  # 9.5e-7
  dist = np.array([[10.0 - ulp], [10.0 - 2 * ulp], [-1.0], [12.5], [10.0]], np.float32)
  h = wp.zeros(5, dtype=float, device="cpu")
  wp.launch(height_from_rays, dim=5, inputs=[wp.array(dist, dtype=float, device="cpu")], outputs=[h], device="cpu")
  assert h.numpy().tolist() == pytest.approx([0.0, -2 * float(ulp), 0.0, 2.5, 0.0], abs=1e-9)
  assert h.numpy()[1] < -1e-6


def test_attribute_stage_observation_is_the_reference_configuration():
  """[2], [6.4] the observation after the 5th topology step has stage flag 1 and shows the rebuilt model at its
  reference configuration with zero velocities: Cheetah root block (theta, z, ...) = (0, 1.25, 0, 0, 0), Crawler root
  block z = 0, quaternion (1, 0, 0, 0), zero velocities; limb rows 0."""
  for task, root in (("cheetah", [0.0, 1.25, 0.0, 0.0, 0.0]), ("crawler", [0.0, 1.0] + [0.0] * 11)):
    env = CoDesignEnv(task, 2, seed=0)
    env.reset()
    for _ in range(5):
      obs, *_ = env.step(zeros(env))
    assert (obs.stage == 1).all()
    md, k = env.spec.max_depth, env.spec.sim_obs_dim
    torch.testing.assert_close(obs.limb_obs[:, 0, md : md + k], torch.tensor(root).expand(2, -1), atol=0, rtol=0)
    assert (obs.limb_obs[:, 1 : len(env.spec.initial), md : md + k] == 0).all()


def test_swimmer_velocity_columns_are_clipped():
  """[6.2] every velocity entry is clipped to [-10, 10], Swimmer's too: root (psi, psi', y', x') and limb
  (q, q', 0, 0) rows, for speeds of +30 (world 0) and -30 (world 1) on every dof (the observation of that state)."""
  env = CoDesignEnv("swimmer", 2, seed=2)
  env.reset()
  grow = torch.ones(2, env.num_limbs, dtype=torch.int64)
  to_control(env, zeros(env, topology=grow))
  env.qvel[0], env.qvel[1] = 30.0, -30.0
  env._observe()  # the observation of the current state
  obs, md = env.obs, env.spec.max_depth
  for w, clip in ((0, 10.0), (1, -10.0)):
    n = int(obs.limb_valid[w].sum())
    assert n > 2
    assert obs.limb_obs[w, 0, md + 1 : md + 4].tolist() == [clip] * 3
    assert obs.limb_obs[w, 1:n, md + 1].tolist() == [clip] * (n - 1)


def test_depth_one_hot_reaches_the_deepest_level():
  """[6.1] the depth one-hot has max_depth columns and the deepest bodies use the last one: Crawler after two
  always-add topology steps has 17 bodies [4.6], by depth 1 root, 4 legs, 8 depth-2 and 4 depth-3 bodies."""
  env = CoDesignEnv("crawler", 2, seed=0)
  env.reset()
  grow = torch.ones(2, env.num_limbs, dtype=torch.int64)
  for _ in range(2):
    obs, *_ = env.step(zeros(env, topology=grow))
  md = env.spec.max_depth
  for w in range(2):
    n = int(obs.limb_valid[w].sum())
    assert n == 17
    one_hot = obs.limb_obs[w, :n, :md]
    assert (one_hot.sum(1) == 1).all()
    assert one_hot.sum(0).tolist() == [1.0, 4.0, 8.0, 4.0]
    names = [env.space.tree.names[int(s)] for s in obs.slot_of_row[w, :n]]
    for r, name in enumerate(names):
      assert int(one_hot[r].argmax()) == (0 if name == "0" else len(name))
