"""MJCF export: invalid designs are refused, and Swimmer's exported scene has no contacts."""

import mujoco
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
