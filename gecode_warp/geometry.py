"""Analytic body geometry, mass and inertia of designs, batched on the device (float64).

This is the runtime path from a design to model fields: bones [3.2], capsules, MuJoCo's capsule
and sphere inertia with the task's density [3.3], and the inert placeholder of absent slots, all
computed by the Warp kernels of `kernels.body_geometry` (the superset model's masked commit writes
the same values straight into its rows). No MJCF is compiled here; the tests compare these
numbers with MuJoCo's compiler.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import warp as wp

from .design import DesignSpace, LimbAttributes
from .kernels.body_geometry import geometry_kernels
from .streams import on_torch_stream


@dataclass
class BodyGeometry:
  """Per-slot model values of N designs (float64, device of the design space).

  Attributes:
    body_pos: [N, S, 3] body frame in the parent frame (root: the root frame's home position).
    bone_end: [N, S, 3] bone end e_b in the root frame.
    fromto: [N, S, 6] capsule start and end in the body frame (root sphere: zeros).
    geom_pos: [N, S, 3], geom_quat: [N, S, 4] (w, x, y, z; geom z axis from the capsule end to its start),
    geom_size: [N, S, 3] (radius, half-length, 0); sphere (radius, 0, 0).
    mass: [N, S]; inertia: [N, S, 3] principal moments in the geom frame;
    ipos: [N, S, 3] and iquat: [N, S, 4] the inertial frame (the geom frame: the same tensors as geom_pos, geom_quat).
  """

  body_pos: torch.Tensor
  bone_end: torch.Tensor
  fromto: torch.Tensor
  geom_pos: torch.Tensor
  geom_quat: torch.Tensor
  geom_size: torch.Tensor
  mass: torch.Tensor
  inertia: torch.Tensor
  ipos: torch.Tensor
  iquat: torch.Tensor


def body_geometry(space: DesignSpace, active: torch.Tensor, attrs: LimbAttributes) -> BodyGeometry:
  """Model values of designs `active` [N, S] bool with attributes `attrs` (see `DesignSpace.decode`).

  One Warp launch (`kernels.body_geometry`) on the designs' device, ordered on torch's current stream.
  """
  n, S = active.shape
  empty = lambda *trailing: torch.empty(n, S, *trailing, dtype=torch.float64, device=active.device)  # noqa: E731
  geom_pos, geom_quat = empty(3), empty(4)
  geom = BodyGeometry(
    body_pos=empty(3),
    bone_end=empty(3),
    fromto=empty(6),
    geom_pos=geom_pos,
    geom_quat=geom_quat,
    geom_size=empty(3),
    mass=empty(),
    inertia=empty(3),
    ipos=geom_pos,
    iquat=geom_quat,
  )
  if n:
    kernel, _ = geometry_kernels(space.spec.family, float(space.spec.density))
    vec3 = lambda t: wp.from_torch(t, dtype=wp.vec3d)  # noqa: E731
    with on_torch_stream(active.device):
      wp.launch(
        kernel,
        dim=(n, S),
        inputs=[*design_arrays(active, attrs), wp.from_torch(space.parent.to(torch.int32))],
        outputs=[
          vec3(geom.body_pos),
          vec3(geom.bone_end),
          wp.from_torch(geom.fromto),
          vec3(geom_pos),
          wp.from_torch(geom_quat, dtype=wp.vec4d),
          vec3(geom.geom_size),
          wp.from_torch(geom.mass),
          vec3(geom.inertia),
        ],
      )
  return geom


def design_arrays(active: torch.Tensor, attrs: LimbAttributes) -> list[wp.array]:
  """Warp views of a design batch, the order the geometry kernels read it: active, offset, radius, ext_start."""
  return [
    wp.from_torch(active.contiguous()),
    wp.from_torch(attrs.offset.contiguous(), dtype=wp.vec3d),
    wp.from_torch(attrs.radius.contiguous()),
    wp.from_torch(attrs.ext_start.contiguous()),
  ]
