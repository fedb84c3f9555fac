"""Warp kernels of the analytic body geometry, mass and inertia of designs [3.2, 3.3] (float64).

One slot's values come from `slot_geometry`, shared by two kernels that a factory builds once per
family and density (`geometry_kernels(family, density)`, both baked in with `wp.static`); only
`geometry` also walks the ancestors for the bone end (`bone_end`):

- `geometry` (launch dim (N, S)) writes every value into float64 arrays, the layout of
  `gecode_warp.geometry.BodyGeometry`;
- `write_design` (launch dim (K, S)) writes the model fields a design changes, float32, straight into
  the rows `target[k]` of a batched mujoco_warp model where `mask[k]` is set; other rows are not
  touched, so a masked commit costs one launch of fixed size.

Per slot s with bone offset o (0 where the slot is absent) and parent p:
  body_pos = o_p (root: 0, planar z 1.25); bone_end = the sum of o over s and its ancestors;
  the capsule runs from start = -ext_start * o/|o| to o in the body frame, half-length
  (|o| + ext_start) / 2, geom z axis from its end to its start (MuJoCo's fromto convention);
  mass and principal inertia of a solid capsule of the task's density (3D root: a sphere at the
  body origin); the inertial frame is the geom frame. An absent slot keeps the inert placeholder:
  zero mass, inertia and frames, identity quaternions and a geom of size ABSENT_GEOM_SIZE.
Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import functools
import math

import warp as wp

from ..scenes.mjcf import ABSENT_GEOM_SIZE

TINY = wp.constant(wp.float64(1.0e-300))
"""Floor of a norm before it divides (a zero vector stays zero)."""
DEGENERATE = wp.constant(wp.float64(1.0e-15))
"""Below this |z x n| the rotation of +z onto n is the identity or the half turn about x."""


@wp.func
def quat_z_to_vec(vec: wp.vec3d) -> wp.vec4d:
  """(w, x, y, z) quaternion rotating +z onto `vec`, as MuJoCo's mju_quatZ2Vec."""
  n = vec / wp.max(wp.length(vec), TINY)
  axis = wp.vec3d(-n[1], n[0], wp.float64(0.0))  # +z x n
  s = wp.length(axis)
  if s < DEGENERATE:
    if n[2] < wp.float64(0.0):
      return wp.vec4d(wp.float64(0.0), wp.float64(1.0), wp.float64(0.0), wp.float64(0.0))
    return wp.vec4d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
  half = wp.float64(0.5) * wp.atan2(s, n[2])
  a = axis * (wp.sin(half) / s)
  return wp.vec4d(wp.cos(half), a[0], a[1], a[2])


@functools.cache
def geometry_kernels(family: str, density: float):
  """The (`geometry`, `write_design`) kernels of a task family and density (see the module docstring).

  Both read, per design row k: active [K, S] bool, offset [K, S] vec3d, radius [K, S], ext_start [K, S] and
  gear [K, S] float64, and the slot tree's parent [S] int32 (-1 for the root).
  """
  sphere_root = family == "3d"
  root_z = 1.25 if family == "planar" else 0.0
  absent_size = float(ABSENT_GEOM_SIZE)
  pi = math.pi

  @wp.func
  def bone_end(k: int, s: int, active: wp.array2d[wp.bool], offset: wp.array2d[wp.vec3d], parent: wp.array[int]):
    """Bone end of slot s of design k in the root frame: the sum of the active offsets of s and its ancestors."""
    end = wp.vec3d(wp.float64(0.0))
    j = s
    while j >= 0:
      if active[k, j]:
        end += offset[k, j]
      j = parent[j]
    return end

  @wp.func
  def slot_geometry(
    k: int,
    s: int,
    active: wp.array2d[wp.bool],
    offset: wp.array2d[wp.vec3d],
    radius: wp.array2d[wp.float64],
    ext_start: wp.array2d[wp.float64],
    parent: wp.array[int],
  ):
    """(body_pos, start, end, geom_pos, geom_quat, geom_size, mass, inertia) of slot s of design k."""
    zero = wp.float64(0.0)
    body_pos = wp.vec3d(zero, zero, wp.float64(wp.static(root_z)))
    p = parent[s]
    if p >= 0:
      body_pos = wp.vec3d(zero)
      if active[k, p]:
        body_pos = offset[k, p]
    identity = wp.vec4d(wp.float64(1.0), zero, zero, zero)
    z3 = wp.vec3d(zero)
    if not active[k, s]:
      absent = wp.float64(wp.static(absent_size))
      return body_pos, z3, z3, z3, identity, wp.vec3d(absent, absent, zero), zero, z3
    r = radius[k, s]
    rho = wp.float64(wp.static(density))
    m_sph = rho * wp.float64(wp.static(4.0 / 3.0 * pi)) * r * r * r
    if wp.static(sphere_root) and s == 0:
      i = wp.float64(0.4) * m_sph * r * r
      return body_pos, z3, z3, z3, identity, wp.vec3d(r, zero, zero), m_sph, wp.vec3d(i, i, i)
    end = offset[k, s]
    length = wp.length(end)
    start = -ext_start[k, s] * (end / wp.max(length, TINY))
    half = wp.float64(0.5) * (length + ext_start[k, s])
    h = wp.float64(2.0) * half
    m_cyl = rho * wp.float64(wp.static(pi)) * r * r * h
    across = m_cyl * (wp.float64(3.0) * r * r + h * h) / wp.float64(12.0) + m_sph * (
      wp.float64(0.4) * r * r + wp.float64(0.25) * h * h + wp.float64(0.375) * h * r
    )
    along = wp.float64(0.5) * m_cyl * r * r + wp.float64(0.4) * m_sph * r * r
    geom_pos = wp.float64(0.5) * (start + end)
    return (
      body_pos,
      start,
      end,
      geom_pos,
      quat_z_to_vec(start - end),
      wp.vec3d(r, half, zero),
      m_cyl + m_sph,
      wp.vec3d(across, across, along),
    )

  @wp.kernel
  def geometry(
    active: wp.array2d[wp.bool],
    offset: wp.array2d[wp.vec3d],
    radius: wp.array2d[wp.float64],
    ext_start: wp.array2d[wp.float64],
    parent: wp.array[int],
    # Out:
    body_pos_out: wp.array2d[wp.vec3d],
    bone_end_out: wp.array2d[wp.vec3d],
    fromto_out: wp.array3d[wp.float64],
    geom_pos_out: wp.array2d[wp.vec3d],
    geom_quat_out: wp.array2d[wp.vec4d],
    geom_size_out: wp.array2d[wp.vec3d],
    mass_out: wp.array2d[wp.float64],
    inertia_out: wp.array2d[wp.vec3d],
  ):
    k, s = wp.tid()
    body_pos, start, end, geom_pos, geom_quat, geom_size, mass, inertia = slot_geometry(
      k, s, active, offset, radius, ext_start, parent
    )
    body_pos_out[k, s] = body_pos
    bone_end_out[k, s] = bone_end(k, s, active, offset, parent)
    for c in range(3):
      fromto_out[k, s, c] = start[c]
      fromto_out[k, s, 3 + c] = end[c]
    geom_pos_out[k, s] = geom_pos
    geom_quat_out[k, s] = geom_quat
    geom_size_out[k, s] = geom_size
    mass_out[k, s] = mass
    inertia_out[k, s] = inertia

  @wp.kernel
  def write_design(
    mask: wp.array[wp.bool],
    target: wp.array[int],
    active: wp.array2d[wp.bool],
    offset: wp.array2d[wp.vec3d],
    radius: wp.array2d[wp.float64],
    ext_start: wp.array2d[wp.float64],
    gear: wp.array2d[wp.float64],
    parent: wp.array[int],
    body_of_slot: wp.array[int],
    geom_of_slot: wp.array[int],
    actuator_of_slot: wp.array[int],
    # Out (float32 model fields [N, nbody|ngeom|nu, C], the geom contact filter [N, ngeom]):
    body_pos_out: wp.array3d[float],
    body_ipos_out: wp.array3d[float],
    body_iquat_out: wp.array3d[float],
    body_mass_out: wp.array2d[float],
    body_inertia_out: wp.array3d[float],
    geom_size_out: wp.array3d[float],
    geom_pos_out: wp.array3d[float],
    geom_quat_out: wp.array3d[float],
    actuator_gear_out: wp.array3d[float],
    geom_active_out: wp.array2d[int],
  ):
    k, s = wp.tid()
    if not mask[k]:
      return
    body_pos, _start, _end, geom_pos, geom_quat, geom_size, mass, inertia = slot_geometry(
      k, s, active, offset, radius, ext_start, parent
    )
    w, b, g = target[k], body_of_slot[s], geom_of_slot[s]
    for c in range(3):
      body_pos_out[w, b, c] = float(body_pos[c])
      body_ipos_out[w, b, c] = float(geom_pos[c])
      body_inertia_out[w, b, c] = float(inertia[c])
      geom_size_out[w, g, c] = float(geom_size[c])
      geom_pos_out[w, g, c] = float(geom_pos[c])
    for c in range(4):
      body_iquat_out[w, b, c] = float(geom_quat[c])
      geom_quat_out[w, g, c] = float(geom_quat[c])
    body_mass_out[w, b] = float(mass)
    geom_active_out[w, g] = wp.where(active[k, s], 1, 0)
    a = actuator_of_slot[s]
    if a >= 0:
      actuator_gear_out[w, a, 0] = wp.where(active[k, s], float(gear[k, s]), 0.0)

  return geometry, write_design
