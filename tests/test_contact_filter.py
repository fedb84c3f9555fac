"""The contact filter's heightfield correction: mujoco_warp contact distances on the gap terrain
and the stairs equal MuJoCo's (the raw mujoco_warp 4.0.0 values are biased by 1.5 x margin)."""

import mujoco
import mujoco_warp as mjw
import numpy as np
import pytest
import torch
import warp as wp
from gecode_warp.kernels.contact_filter import install_contact_filter

from gecode_warp import DesignSpace
from gecode_warp.export import export_mjcf

# task, world placements (root slide x, root height) over the terrain, and the geom whose contact is checked
CASES = {
  # TerrainCrosser: foot bottom 0.05 below the torso frame offset; platform top 0.5 at x in [-1.33, 0.94]
  "terraincrosser": [
    (-0.6 + 0.3 * i, 1.25 - 0.05 + gap) for i, gap in enumerate((0.0005, 0.0002, -0.001, -0.003, 0.002))
  ],
  # Stepper: root sphere (r 0.25) above the first tread (z 0.395, x in [2.5, 4.49]), legs within it
  "stepper": [(3.1 + 0.2 * i, 0.395 + 0.25 + gap) for i, gap in enumerate((0.004, 0.001, -0.002, -0.006, 0.02))],
}


def set_pose(spec, qpos, x, z):
  if spec.family == "3d":
    qpos[0], qpos[2] = x, z
  else:
    qpos[0], qpos[1] = x, z


def c_contacts(native, spec, x, z):
  """MuJoCo C's contacts of the pose: sorted distances and (distance, position) pairs."""
  data = mujoco.MjData(native)
  data.qpos[:] = native.qpos0
  set_pose(spec, data.qpos, x, z)
  mujoco.mj_forward(native, data)
  return [(c.dist, np.array(c.pos)) for c in data.contact[: data.ncon]]


def warp_contacts(name):
  """The task's initial design in one mujoco_warp world per pose of CASES, contact filter installed, after one
  forward: the model, the per-world poses and the kept contacts (world, distance, position, normal z)."""
  space = DesignSpace(name)
  native = mujoco.MjModel.from_xml_string(export_mjcf(space, space.initial(1)))
  poses = CASES[name]
  m = mjw.put_model(native)
  d = mjw.make_data(native, nworld=len(poses), nconmax=16, njmax=64)
  install_contact_filter(m, wp.array(np.ones((len(poses), native.ngeom), np.int32), dtype=int))
  qpos = wp.to_torch(d.qpos)
  qpos[:] = torch.from_numpy(native.qpos0).float()
  for w, (x, z) in enumerate(poses):
    set_pose(space.spec, qpos[w], x, z)
  mjw.forward(m, d)
  n = int(wp.to_torch(d.nacon)[0])
  kept = (wp.to_torch(d.contact.type)[:n] & 1) == 1
  world = wp.to_torch(d.contact.worldid)[:n][kept]
  dist = wp.to_torch(d.contact.dist)[:n][kept]
  pos = wp.to_torch(d.contact.pos)[:n][kept]
  normal_z = wp.to_torch(d.contact.frame)[:n, 0, 2][kept]
  return space, native, poses, world, dist, pos, normal_z


@pytest.mark.parametrize("name", sorted(CASES))
def test_heightfield_contact_distance_matches_mujoco(name):
  space, native, poses, world, dist, _, normal_z = warp_contacts(name)
  for w, (x, z) in enumerate(poses):
    ours = dist[world == w]
    ref = sorted(round(r, 6) for r, _ in c_contacts(native, space.spec, x, z))
    if not ref:
      assert ours.numel() == 0
      continue
    assert ours.numel() >= 1
    # mujoco_warp keeps duplicates C merges (or the reverse); every kept distance is one of C's
    for value in ours.tolist():
      assert min(abs(value - r) for r in ref) < 2e-5, (w, ours.tolist(), ref)
    assert (normal_z[world == w].abs() > 0.9).all()


@pytest.mark.parametrize("name", sorted(CASES))
def test_heightfield_contact_position_matches_mujoco(name):
  """Each kept contact's height is that of C's nearest contact (by distance and position): the filter moves the point
  along the (vertical) normal by the heightfield's margin shift as well (0.25 x margin off when uncorrected). Along
  the surface the two collision routines may pick different points of a flat contact patch."""
  space, native, poses, world, dist, pos, _ = warp_contacts(name)
  checked = 0
  for w, (x, z) in enumerate(poses):
    ref = c_contacts(native, space.spec, x, z)
    for i in torch.nonzero(world == w).flatten().tolist():
      ours = pos[i].double().numpy()
      _, near = min(ref, key=lambda r: abs(r[0] - float(dist[i])) + np.abs(r[1] - ours).sum())
      assert abs(near[2] - ours[2]) < 2e-5, (w, ours, near)
      checked += 1
  assert checked >= 1
