"""Analytic body geometry, mass and inertia of designs, batched on the device (torch, float64).

This is the runtime path from a design to model fields: bones [3.2], capsules, MuJoCo's capsule
and sphere inertia with the task's density [3.3], and the inert placeholder of absent slots.
No MJCF is compiled here; the tests compare these numbers with MuJoCo's compiler.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .design import DesignSpace, LimbAttributes
from .scenes.mjcf import ABSENT_GEOM_SIZE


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
    ipos: [N, S, 3] and iquat: [N, S, 4] the inertial frame (= geom frame).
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


def quat_z_to_vec(vec: torch.Tensor) -> torch.Tensor:
  """[..., 4] quaternion (w, x, y, z) rotating +z onto `vec` [..., 3], as MuJoCo's mju_quatZ2Vec."""
  n = vec / vec.norm(dim=-1, keepdim=True).clamp_min(1e-300)
  z = torch.zeros_like(n)
  z[..., 2] = 1.0
  axis = torch.linalg.cross(z, n)
  s = axis.norm(dim=-1, keepdim=True)
  half = 0.5 * torch.atan2(s, n[..., 2:3])
  q = torch.cat([torch.cos(half), torch.sin(half) * axis / s.clamp_min(1e-300)], -1)
  flip = torch.zeros_like(q)
  flip[..., 1] = 1.0
  unit = torch.zeros_like(q)
  unit[..., 0] = 1.0
  degenerate = s < 1e-15
  return torch.where(degenerate, torch.where(n[..., 2:3] < 0.0, flip, unit), q)


def capsule_mass_inertia(density: float, radius: torch.Tensor, half_length: torch.Tensor):
  """Mass [...] and principal inertia [..., 3] (x, y across, z along) of a solid capsule."""
  r, h = radius, 2.0 * half_length
  m_cyl = density * math.pi * r * r * h
  m_sph = density * (4.0 / 3.0) * math.pi * r**3
  across = m_cyl * (3.0 * r * r + h * h) / 12.0 + m_sph * (0.4 * r * r + 0.25 * h * h + 0.375 * h * r)
  along = 0.5 * m_cyl * r * r + 0.4 * m_sph * r * r
  return m_cyl + m_sph, torch.stack([across, across, along], -1)


def sphere_mass_inertia(density: float, radius: torch.Tensor):
  """Mass [...] and principal inertia [..., 3] of a solid sphere."""
  mass = density * (4.0 / 3.0) * math.pi * radius**3
  return mass, (0.4 * mass * radius * radius)[..., None].expand(radius.shape + (3,))


def body_geometry(space: DesignSpace, active: torch.Tensor, attrs: LimbAttributes) -> BodyGeometry:
  """Model values of designs `active` [N, S] bool with attributes `attrs` (see `DesignSpace.decode`)."""
  spec = space.spec
  n, S = active.shape
  dev = active.device
  act = active[..., None]
  offset = torch.where(act, attrs.offset, 0.0)
  # bone ends, parents before children: s_b = e_parent, e_b = s_b + o_b (3D root offset is 0)
  bone_end = offset.clone()
  for level in space.levels:
    bone_end[:, level] = bone_end[:, space.parent[level]] + offset[:, level]
  body_pos = torch.zeros(n, S, 3, dtype=torch.float64, device=dev)
  body_pos[:, 1:] = offset[:, space.parent[1:]]
  if spec.family == "planar":
    body_pos[:, 0, 2] = 1.25
  length = offset.norm(dim=-1)
  direction = offset / length[..., None].clamp_min(1e-300)
  start = -attrs.ext_start[..., None] * direction
  fromto = torch.cat([start, offset], -1)
  half_length = 0.5 * (length + attrs.ext_start)
  geom_pos = 0.5 * (start + offset)
  geom_quat = quat_z_to_vec(start - offset)  # MuJoCo's fromto convention: z from the end to the start
  mass, inertia = capsule_mass_inertia(spec.density, attrs.radius, half_length)
  geom_size = torch.stack([attrs.radius, half_length, torch.zeros_like(half_length)], -1)
  identity = torch.zeros(n, S, 4, dtype=torch.float64, device=dev)  # filled, not copied from the host
  identity[..., 0] = 1.0
  if spec.family == "3d":  # the root is a sphere at its frame origin
    m0, i0 = sphere_mass_inertia(spec.density, attrs.radius[:, 0])
    mass = mass.clone()
    mass[:, 0] = m0
    inertia = inertia.clone()
    inertia[:, 0] = i0
    geom_size[:, 0] = torch.stack([attrs.radius[:, 0], torch.zeros_like(m0), torch.zeros_like(m0)], -1)
    geom_pos[:, 0] = 0.0
    geom_quat = geom_quat.clone()
    geom_quat[:, 0] = identity[:, 0]
    fromto[:, 0] = 0.0
  absent_size = torch.zeros(3, dtype=torch.float64, device=dev)
  absent_size[:2] = ABSENT_GEOM_SIZE
  return BodyGeometry(
    body_pos=body_pos,
    bone_end=bone_end,
    fromto=torch.where(act, fromto, 0.0),
    geom_pos=torch.where(act, geom_pos, 0.0),
    geom_quat=torch.where(act, geom_quat, identity),
    geom_size=torch.where(act, geom_size, absent_size),
    mass=torch.where(active, mass, 0.0),
    inertia=torch.where(act, inertia, 0.0),
    ipos=torch.where(act, geom_pos, 0.0),
    iquat=torch.where(act, geom_quat, identity),
  )
