"""Export one world's design as a standalone, native MJCF (only its active limbs)."""

from __future__ import annotations

import torch

from .design import DesignSpace, DesignState
from .geometry import body_geometry
from .scenes.mjcf import scene_mjcf
from .superset import to_scene_design


def export_mjcf(space: DesignSpace, state: DesignState, world: int = 0, *, model_name: str | None = None) -> str:
  """MJCF text of world `world`'s design in `state`: the task's scene with only the active limbs.

  Bodies are named by the spec's rule ("0", "1", "21", ...), joints and motors `<name>_joint`;
  coordinates are local (body `pos` relative to the parent, capsule `fromto` in the body frame).
  Load it with `mujoco.MjModel.from_xml_string`.
  """
  if not 0 <= world < state.num_worlds:
    raise ValueError(f"world must be in [0, {state.num_worlds}), got {world}")
  one = state.select(torch.tensor([world], device=state.slot_active.device))
  space.check_valid(one)
  attrs = space.decode(one)
  geom = body_geometry(space, one.slot_active, attrs)
  design = to_scene_design(space, one.slot_active, attrs, geom, 0)
  return scene_mjcf(space.spec, space.tree, design, mode="native", model_name=model_name)
