"""Masked kernels for the model constants MuJoCo derives from a design (`mj_setConst`).

Each kernel runs over every world and returns at once where `mask[world] == 0`, so the launch sizes
never depend on how many designs are committed. The inertial constants read the qpos0 kinematics
(`xipos`, `subtree_com`, `cdof`) and the inverse joint-space inertia `minv` of the world:

- `subtree_mass`: body_subtreemass = sum of body_mass over the body's subtree.
- `mass_matrix_inverse`: M^-1 of the world from the CSR lower triangle of M (dense Cholesky in float64).
- `geom_bounds`: geom_rbound and the local geom_aabb of sphere, capsule and box geoms.
- `body_invweight0`: mean diagonal of J M^-1 J^T over the 3 translational and the 3 rotational rows
  of the body's Jacobian at its centre of mass; a component below mjMINVAL takes the other's value.
- `dof_invweight0`: diagonal of M^-1, averaged over the translational and the rotational dofs of a
  free joint.
- `actuator_acc0`: |gear| * ||M^-1 e_dof|| for joint actuators (the norm of M^-1 times the moment).
"""

from __future__ import annotations

import warp as wp

GEOM_SPHERE = wp.constant(2)
GEOM_CAPSULE = wp.constant(3)
GEOM_BOX = wp.constant(6)
MINVAL = wp.constant(1.0e-15)


@wp.kernel
def subtree_mass(
  mask: wp.array[int],
  body_subtreenum: wp.array[int],
  body_mass: wp.array2d[float],
  # Out:
  body_subtreemass_out: wp.array2d[float],
):
  """Launch dim (N, nbody): the subtree of body b is the contiguous range [b, b + subtreenum[b])."""
  world, body = wp.tid()
  if mask[world] == 0:
    return
  total = float(0.0)
  for j in range(body, body + body_subtreenum[body]):
    total += body_mass[world, j]
  body_subtreemass_out[world, body] = total


@wp.kernel
def mass_matrix_inverse(
  mask: wp.array[int],
  m_rows: wp.array[int],
  m_cols: wp.array[int],
  m_values: wp.array2d[float],
  work: wp.array3d[wp.float64],
  # Out:
  minv_out: wp.array3d[float],
):
  """Launch dim N. Entry e of M's lower triangle (`m_cols[e] <= m_rows[e]`) holds `m_values[world, e]`.

  `work` [nv, nv, N] float64 is scratch for the lower triangle: M, then its Cholesky factor L in place, then L^-1 in
  place (column by column, each column top-down, so every entry read still holds L); M^-1 = L^-T L^-1. The world is
  its last axis, so the threads of a warp (neighbouring worlds) read and write neighbouring addresses."""
  world = wp.tid()
  if mask[world] == 0:
    return
  nv = work.shape[0]
  for i in range(nv):
    for j in range(i + 1):
      work[i, j, world] = wp.float64(0.0)
  for e in range(m_rows.shape[0]):
    work[m_rows[e], m_cols[e], world] = wp.float64(m_values[world, e])
  for j in range(nv):
    diag = work[j, j, world]
    for k in range(j):
      diag -= work[j, k, world] * work[j, k, world]
    diag = wp.sqrt(diag)
    work[j, j, world] = diag
    for i in range(j + 1, nv):
      acc = work[i, j, world]
      for k in range(j):
        acc -= work[i, k, world] * work[j, k, world]
      work[i, j, world] = acc / diag
  for j in range(nv):
    work[j, j, world] = wp.float64(1.0) / work[j, j, world]
    for i in range(j + 1, nv):
      acc = wp.float64(0.0)
      for k in range(j, i):
        acc += work[i, k, world] * work[k, j, world]
      work[i, j, world] = -acc / work[i, i, world]
  for a in range(nv):
    for b in range(a + 1):
      acc = wp.float64(0.0)
      for k in range(a, nv):
        acc += work[k, a, world] * work[k, b, world]
      minv_out[world, a, b] = float(acc)
      minv_out[world, b, a] = float(acc)


@wp.kernel
def geom_bounds(
  mask: wp.array[int],
  geoms: wp.array[int],
  geom_type: wp.array[int],
  geom_size: wp.array2d[wp.vec3],
  # Out:
  geom_rbound_out: wp.array2d[float],
  geom_aabb_out: wp.array3d[wp.vec3],
):
  """Launch dim (N, G) over the designed geoms `geoms` [G] (sphere, capsule or box)."""
  world, j = wp.tid()
  if mask[world] == 0:
    return
  g = geoms[j]
  size = geom_size[world, g]
  half = size
  rbound = wp.length(size)
  if geom_type[g] == GEOM_SPHERE:
    half = wp.vec3(size[0])
    rbound = size[0]
  elif geom_type[g] == GEOM_CAPSULE:
    half = wp.vec3(size[0], size[0], size[0] + size[1])
    rbound = size[0] + size[1]
  geom_rbound_out[world, g] = rbound
  geom_aabb_out[world, g, 0] = wp.vec3(0.0)
  geom_aabb_out[world, g, 1] = half


@wp.kernel
def body_invweight0(
  mask: wp.array[int],
  bodies: wp.array[int],
  body_rootid: wp.array[int],
  body_dofs: wp.array2d[int],
  xipos: wp.array2d[wp.vec3],
  subtree_com: wp.array2d[wp.vec3],
  cdof: wp.array2d[wp.spatial_vector],
  minv: wp.array3d[float],
  # Out:
  body_invweight0_out: wp.array2d[wp.vec2],
):
  """Launch dim (N, B) over the designed bodies `bodies` [B]; `body_dofs` [B, C] lists the dofs that
  move each body (-1 padded): its Jacobian column of dof d is (cdof_ang x r + cdof_lin, cdof_ang)."""
  world, j = wp.tid()
  if mask[world] == 0:
    return
  b = bodies[j]
  r = xipos[world, b] - subtree_com[world, body_rootid[b]]
  trans = float(0.0)
  rot = float(0.0)
  for p in range(body_dofs.shape[1]):
    dp = body_dofs[j, p]
    if dp >= 0:
      ang_p = wp.spatial_top(cdof[world, dp])
      lin_p = wp.spatial_bottom(cdof[world, dp]) + wp.cross(ang_p, r)
      for q in range(body_dofs.shape[1]):
        dq = body_dofs[j, q]
        if dq >= 0:
          ang_q = wp.spatial_top(cdof[world, dq])
          lin_q = wp.spatial_bottom(cdof[world, dq]) + wp.cross(ang_q, r)
          w = minv[world, dp, dq]
          trans += w * wp.dot(lin_p, lin_q)
          rot += w * wp.dot(ang_p, ang_q)
  trans = trans / 3.0
  rot = rot / 3.0
  if trans < MINVAL and rot > MINVAL:
    trans = rot
  elif rot < MINVAL and trans > MINVAL:
    rot = trans
  body_invweight0_out[world, b] = wp.vec2(trans, rot)


@wp.kernel
def dof_invweight0(
  mask: wp.array[int],
  dof_group: wp.array2d[int],
  minv: wp.array3d[float],
  # Out:
  dof_invweight0_out: wp.array2d[float],
):
  """Launch dim (N, nv); `dof_group` [nv, 3] lists the dofs averaged into each dof (-1 padded)."""
  world, dof = wp.tid()
  if mask[world] == 0:
    return
  total = float(0.0)
  count = float(0.0)
  for k in range(3):
    d = dof_group[dof, k]
    if d >= 0:
      total += minv[world, d, d]
      count += 1.0
  dof_invweight0_out[world, dof] = total / count


@wp.kernel
def actuator_acc0(
  mask: wp.array[int],
  actuator_dof: wp.array[int],
  actuator_gear: wp.array2d[wp.spatial_vector],
  minv: wp.array3d[float],
  # Out:
  actuator_acc0_out: wp.array2d[float],
):
  """Launch dim (N, nu) over joint actuators; `actuator_dof` [nu] is the dof each one drives."""
  world, a = wp.tid()
  if mask[world] == 0:
    return
  d = actuator_dof[a]
  norm2 = float(0.0)
  for i in range(minv.shape[1]):
    norm2 += minv[world, i, d] * minv[world, i, d]
  actuator_acc0_out[world, a] = wp.abs(actuator_gear[world, a][0]) * wp.sqrt(norm2)
