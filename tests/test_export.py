"""MJCF export: invalid designs are refused; the exported scenes have the spec's joints, friction and floors."""

import math

import mujoco
import numpy as np
import pytest
import torch

from gecode_warp import DesignSpace
from gecode_warp.export import export_mjcf


def test_export_refuses_a_limb_whose_parent_is_inactive():
  space = DesignSpace("cheetah")
  state = space.initial(2)
  leg = int(space.tree.initial_slots[1])
  state.slot_active[1, int(space.tree.children[leg, 0])] = True  # a child of the first leg, the leg removed
  state.slot_active[1, leg] = False
  assert export_mjcf(space, state, 0).startswith("<mujoco")  # world 0 is untouched
  with pytest.raises(ValueError, match="active slot with an inactive parent"):
    export_mjcf(space, state, 1)


def test_swimmer_floor_never_collides():
  """Spec section 7.3: the floor has conaffinity 0, so no contacts exist at all, even for limbs (radius up to 0.2)
  that reach the floor plane at z = -0.1."""
  space = DesignSpace("swimmer")
  state = space.random(8, torch.Generator().manual_seed(0))
  for world in range(8):
    model = mujoco.MjModel.from_xml_string(export_mjcf(space, state, world))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.geom("floor").conaffinity == 0
    assert data.ncon == 0, world


def exported(task):
  space = DesignSpace(task)
  return mujoco.MjModel.from_xml_string(export_mjcf(space, space.initial(1)))


def test_hinge_axes_are_the_spec_tables():
  """[7.1-7.3] limb hinge axes of the initial designs; in 3D, positive joint motion moves the leg tip down."""
  r = math.sqrt(0.5)
  axes = {
    "crawler": {"1": (-r, r, 0), "2": (-r, -r, 0), "3": (r, -r, 0), "4": (r, r, 0)},
    "walker-regular": {"1": (0, -1, 0), "2": (0, -1, 0)},
    "swimmer": {"1": (0, 0, 1)},
  }
  for task, want in axes.items():
    model = exported(task)
    for body, axis in want.items():
      np.testing.assert_allclose(model.jnt_axis[model.joint(f"{body}_joint").id], axis, atol=1e-6)
  model = exported("crawler")
  data = mujoco.MjData(model)
  data.qpos[model.jnt_qposadr[model.joint("1_joint").id]] = 0.3
  mujoco.mj_kinematics(model, data)
  leg = model.body("1").id
  tip = data.xpos[leg] + data.xmat[leg].reshape(3, 3) @ np.array([0.4, 0.4, 0.0])
  assert tip[2] == pytest.approx(-math.hypot(0.4, 0.4) * math.sin(0.3), abs=1e-9)


def test_root_joints_and_armature():
  """[7.2] rootx along x, rootz along z with reference 1.25, the root hinge about +y, all with armature and damping 0
  (limbs armature 1); [7.3] every Swimmer joint has armature 0.1."""
  model = exported("cheetah")
  for name, axis in (("rootx", (1, 0, 0)), ("rootz", (0, 0, 1)), ("rooty", (0, 1, 0))):
    joint = model.joint(name).id
    np.testing.assert_array_equal(model.jnt_axis[joint], axis)
    assert model.dof_armature[model.jnt_dofadr[joint]] == 0.0
    assert model.dof_damping[model.jnt_dofadr[joint]] == 0.0
  assert model.qpos0[model.jnt_qposadr[model.joint("rootz").id]] == 1.25
  assert model.dof_armature[model.jnt_dofadr[model.joint("1_joint").id]] == 1.0
  np.testing.assert_allclose(exported("swimmer").dof_armature, 0.1)


def test_planar_friction_and_floors():
  """[7.2] planar sliding friction 0.9 on the torso and 2.0 on legs; [7.3] Swimmer's floor plane at z = -0.1;
  [7.1] the 3D floor at z = 0."""
  model = exported("walker-regular")
  assert model.geom_friction[model.geom("0_geom").id, 0] == pytest.approx(0.9)
  assert model.geom_friction[model.geom("1_geom").id, 0] == pytest.approx(2.0)
  for task, floor_z in (("swimmer", -0.1), ("crawler", 0.0)):
    model = exported(task)
    assert model.geom_pos[model.geom("floor").id, 2] == pytest.approx(floor_z, abs=1e-12)


def test_swimmer_root_frame_is_the_origin():
  """[7.3] Swimmer's root body sits at (0, 0, 0); only the planar torso starts at z 1.25."""
  model = exported("swimmer")
  np.testing.assert_array_equal(model.body_pos[model.body("0").id], [0.0, 0.0, 0.0])
