"""Warp kernels of the co-design env: limb observations, rewards and terminations [6, 8, 10].

Each kernel is built once per task by a factory (`make_observation_kernel(spec, layout)`, ...)
that bakes the task's family, observation layout and constants in with `wp.static`, so a launch
takes only arrays. Rows are creation-order limbs; slots index the superset model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import warp as wp

VEL_CLIP = 10.0
"""Every velocity entry of an observation is clipped to [-VEL_CLIP, VEL_CLIP] [6.2]."""


@dataclass(frozen=True)
class RootLayout:
  """qpos/qvel addresses of the root (and Pusher cube) coordinates in the superset model."""

  cube_qpos: int = -1
  """qpos address of the cube's x slide (y follows); -1 without a cube."""


@wp.func
def _clip_vel(v: float) -> float:
  return wp.clamp(v, -VEL_CLIP, VEL_CLIP)


def make_observation_kernel(spec, layout: RootLayout):
  """Kernel writing limb_obs [N, L, D] (launch dim (N, L)) for task `spec`.

  Inputs: stage [N] int32 (0/1 design, 2 control), fresh [N] int32 (the episode's reset
  observation), qpos [N, nq], qvel [N, nv], h_ground [N] (Stepper height above the terrain),
  slot_of_row [N, L] int32, num_limbs [N] int32, latent [N, S, 5] float32, slot_depth [S],
  slot_qpos [S] and slot_dof [S] int32 (hinge addresses, -1 for the root).
  """
  family = spec.family
  md = spec.max_depth
  k = spec.sim_obs_dim
  has_cube = spec.has_cube
  stepper = spec.terrain in ("stairs", "stairs_hard")
  gap = spec.terrain == "gap"
  design_root_z = float(spec.design_root_z)
  cube_qpos = layout.cube_qpos
  cube_offset = wp.vec3(1.2, 0.0, 1.02) if spec.cube_point == "box_centre" else wp.vec3(0.0, 0.0, 0.0)
  sim0 = md  # first column of the simulator block
  lat0 = md + k  # first latent column

  @wp.kernel
  def observation(
    stage: wp.array[int],
    fresh: wp.array[int],
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    h_ground: wp.array[float],
    slot_of_row: wp.array2d[int],
    num_limbs: wp.array[int],
    latent: wp.array3d[float],
    slot_depth: wp.array[int],
    slot_qpos: wp.array[int],
    slot_dof: wp.array[int],
    # Out:
    obs_out: wp.array3d[float],
  ):
    w, r = wp.tid()
    for c in range(obs_out.shape[2]):
      obs_out[w, r, c] = 0.0
    if r >= num_limbs[w]:
      return
    s = slot_of_row[w, r]
    obs_out[w, r, slot_depth[s]] = 1.0
    for i in range(5):
      obs_out[w, r, lat0 + i] = latent[w, s, i]
    control = stage[w] == 2
    if wp.static(family == "3d"):
      if s == 0:
        if control:
          z = qpos[w, 2]
          if wp.static(stepper):
            z = h_ground[w]
          obs_out[w, r, sim0] = z
          for i in range(4):
            obs_out[w, r, sim0 + 1 + i] = qpos[w, 3 + i]
          for i in range(6):
            obs_out[w, r, sim0 + 5 + i] = _clip_vel(qvel[w, i])
          if wp.static(has_cube):
            cube = wp.vec3(qpos[w, cube_qpos], qpos[w, cube_qpos + 1], 0.0) + cube_offset
            root = wp.vec3(qpos[w, 0], qpos[w, 1], qpos[w, 2])
            for i in range(3):
              obs_out[w, r, sim0 + 11 + i] = cube[i] - root[i]
        else:  # the reference configuration [6.4]: root lifted only in the reset observation
          z = float(0.0)
          if fresh[w] != 0:
            z = design_root_z
          obs_out[w, r, sim0] = z
          obs_out[w, r, sim0 + 1] = 1.0
          if wp.static(has_cube):
            for i in range(3):
              obs_out[w, r, sim0 + 11 + i] = cube_offset[i]
            obs_out[w, r, sim0 + 13] = cube_offset[2] - z
      elif control:
        obs_out[w, r, sim0 + k - 2] = qpos[w, slot_qpos[s]]
        obs_out[w, r, sim0 + k - 1] = _clip_vel(qvel[w, slot_dof[s]])
    elif wp.static(family == "planar"):
      col = sim0
      if wp.static(gap):
        if control:
          x = qpos[w, 0] / 3.2
          obs_out[w, r, col] = x - wp.trunc(x)
        col = sim0 + 1
      if s == 0:
        if control:
          obs_out[w, r, col] = qpos[w, 2]
          obs_out[w, r, col + 1] = qpos[w, 1]
          obs_out[w, r, col + 2] = _clip_vel(qvel[w, 2])
          obs_out[w, r, col + 3] = _clip_vel(qvel[w, 1])
          obs_out[w, r, col + 4] = _clip_vel(qvel[w, 0])
        else:
          obs_out[w, r, col + 1] = 1.25
      elif control:
        obs_out[w, r, col] = qpos[w, slot_qpos[s]]
        obs_out[w, r, col + 2] = _clip_vel(qvel[w, slot_dof[s]])
    else:  # swimmer
      if control:
        if s == 0:
          obs_out[w, r, sim0] = qpos[w, 2]
          obs_out[w, r, sim0 + 1] = _clip_vel(qvel[w, 2])
          obs_out[w, r, sim0 + 2] = _clip_vel(qvel[w, 1])
          obs_out[w, r, sim0 + 3] = _clip_vel(qvel[w, 0])
        else:
          obs_out[w, r, sim0] = qpos[w, slot_qpos[s]]
          obs_out[w, r, sim0 + 1] = _clip_vel(qvel[w, slot_dof[s]])

  return observation


def make_reward_kernel(spec, layout: RootLayout):
  """Kernel writing reward [N] and terminated [N] int32 of control worlds (launch dim N) [8, 10]: 1 ends by the
  task's rule, 2 on a non-finite state or reward.

  Inputs: control [N] int32 (the world took a control step), root_x_before [N], cube_before
  [N, 2] (Pusher cube slides), qpos [N, nq], qvel [N, nv], qacc [N, nv], h_ground [N], action [N, L] raw
  control per creation-order row, num_limbs [N] int32. Non-finite states and rewards terminate with reward 0.
  """
  family = spec.family
  dt = float(spec.dt)
  ctrl_w = float(spec.ctrl_cost_weight)
  has_cube = spec.has_cube
  lateral_w = float(spec.cube_lateral_weight)
  proximity_w = float(spec.cube_proximity_weight)
  cube_qpos = layout.cube_qpos
  cube_offset = wp.vec3(1.2, 0.0, 1.02) if spec.cube_point == "box_centre" else wp.vec3(0.0, 0.0, 0.0)
  check_finite = spec.check_finite
  use_min = spec.min_height is not None
  use_max = spec.max_height is not None
  min_h = float(spec.min_height) if use_min else 0.0
  max_h = float(spec.max_height) if use_max else 0.0
  ground_ref = spec.height_reference == "ground"
  use_tilt = spec.max_tilt_deg is not None
  max_tilt = math.radians(spec.max_tilt_deg) if use_tilt else 0.0
  tilt_strict = spec.tilt_strict
  use_pitch = spec.max_pitch_deg is not None
  max_pitch = math.radians(spec.max_pitch_deg) if use_pitch else 0.0

  @wp.kernel
  def reward_termination(
    control: wp.array[int],
    root_x_before: wp.array[float],
    cube_before: wp.array2d[float],
    qpos: wp.array2d[float],
    qvel: wp.array2d[float],
    qacc: wp.array2d[float],
    h_ground: wp.array[float],
    action: wp.array2d[float],
    num_limbs: wp.array[int],
    # Out:
    reward_out: wp.array[float],
    terminated_out: wp.array[int],
  ):
    w = wp.tid()
    reward_out[w] = 0.0
    terminated_out[w] = 0
    if control[w] == 0:
      return
    if wp.static(check_finite):
      finite = bool(True)
      for i in range(qpos.shape[1]):
        if not wp.isfinite(qpos[w, i]):
          finite = False
      for i in range(qvel.shape[1]):
        if not (wp.isfinite(qvel[w, i]) and wp.isfinite(qacc[w, i])):
          finite = False
      if not finite:
        terminated_out[w] = 2
        return
    n = num_limbs[w]
    cost = float(0.0)
    for r in range(1, n):
      cost += action[w, r] * action[w, r]
    cost = ctrl_w * cost / float(wp.max(n - 1, 1))
    reward = float(0.0)
    if wp.static(has_cube):
      cx = qpos[w, cube_qpos]
      cy = qpos[w, cube_qpos + 1]
      root = wp.vec3(qpos[w, 0], qpos[w, 1], qpos[w, 2])
      gap = wp.length(wp.vec3(cx, cy, 0.0) + cube_offset - root)
      reward = (cx - cube_before[w, 0]) / dt - lateral_w * wp.abs(cy - cube_before[w, 1]) / dt
      reward += proximity_w / (1.0 + gap)
    else:
      reward = (qpos[w, 0] - root_x_before[w]) / dt
    reward -= cost
    if not wp.isfinite(reward):  # a non-finite motor command (or state of a task without the state check)
      terminated_out[w] = 2
      return
    reward_out[w] = reward
    done = bool(False)
    if wp.static(family == "3d"):
      z = qpos[w, 2]
      if wp.static(ground_ref):
        z = h_ground[w]
      if wp.static(use_min):
        done = done or z <= min_h
      if wp.static(use_max):
        done = done or z >= max_h
      if wp.static(use_tilt):
        qw, qx, qy, qz = qpos[w, 3], qpos[w, 4], qpos[w, 5], qpos[w, 6]
        rzz = 1.0 - 2.0 * (qx * qx + qy * qy) / (qw * qw + qx * qx + qy * qy + qz * qz)
        tilt = wp.acos(wp.clamp(rzz, -1.0, 1.0))
        if wp.static(tilt_strict):
          done = done or tilt > max_tilt
        else:
          done = done or tilt >= max_tilt
    elif wp.static(family == "planar"):
      z = qpos[w, 1]
      if wp.static(use_min):
        done = done or z <= min_h
      if wp.static(use_max):
        done = done or z >= max_h
      if wp.static(use_pitch):
        done = done or wp.abs(qpos[w, 2]) >= max_pitch
    if done:
      terminated_out[w] = 1

  return reward_termination


@wp.kernel
def height_ray_origins(qpos: wp.array2d[float], pnt_out: wp.array2d[wp.vec3]):
  """Ray origin (x, y, z + 10) above each world's root (3D family), launch dim N."""
  w = wp.tid()
  pnt_out[w, 0] = wp.vec3(qpos[w, 0], qpos[w, 1], qpos[w, 2] + 10.0)


@wp.kernel
def height_from_rays(dist: wp.array2d[float], h_out: wp.array[float]):
  """Height above the terrain from a downward ray cast 10 m above the root [9.2]."""
  w = wp.tid()
  d = dist[w, 0]
  h = float(0.0)
  if d >= 0.0:
    h = d - 10.0
    if h > -1.0e-6 and h < 0.0:
      h = 0.0
  h_out[w] = h


def make_ground_contact_kernel(ground_geoms: tuple[int, ...]):
  """Kernel flagging worlds (mask [N] int32) with a solver contact on a ground geom, launch dim naconmax
  (TerrainCrosser's raise-until-clear)."""
  g0 = ground_geoms[0]
  g1 = ground_geoms[-1]

  @wp.kernel
  def ground_contacts(
    nacon: wp.array[int],
    contact_geom: wp.array[wp.vec2i],
    contact_worldid: wp.array[int],
    contact_type: wp.array[int],
    mask: wp.array[int],
    # Out:
    touching_out: wp.array[int],
  ):
    c = wp.tid()
    if c >= nacon[0] or (contact_type[c] & 1) == 0:
      return
    w = contact_worldid[c]
    if mask[w] == 0:
      return
    geoms = contact_geom[c]
    ground = (geoms[0] >= g0 and geoms[0] <= g1) or (geoms[1] >= g0 and geoms[1] <= g1)
    if ground:
      touching_out[w] = 1

  return ground_contacts


@wp.kernel
def lift_candidate(
  mask: wp.array[int],
  root_z: wp.array[float],
  low: wp.array[int],
  high: wp.array[int],
  lift: float,
  # Out:
  qpos_out: wp.array2d[float],
):
  """Launch dim N: put the planar root (rootz, qpos column 1) of each masked world at root_z + k * lift, k the middle
  (low + high) // 2 of its search interval of raise counts (k = low once the interval is one count)."""
  w = wp.tid()
  if mask[w] != 0:
    qpos_out[w, 1] = root_z[w] + float((low[w] + high[w]) // 2) * lift


@wp.kernel
def lift_bisect(
  mask: wp.array[int],
  touching: wp.array[int],
  # Out:
  low_out: wp.array[int],
  high_out: wp.array[int],
):
  """Launch dim N: halve each masked world's interval [low, high] of raise counts at its tested middle k: the first
  clear count lies above k if the world touched the ground at k, else at or below it."""
  w = wp.tid()
  if mask[w] == 0 or low_out[w] >= high_out[w]:
    return
  k = (low_out[w] + high_out[w]) // 2
  if touching[w] != 0:
    low_out[w] = k + 1
  else:
    high_out[w] = k
