"""Masked kernels for the model constants MuJoCo derives from a design (`mj_setConst`).

Each kernel runs over every world and returns at once where `mask[world] == 0`, so the launch sizes
never depend on how many designs are committed. The inertial constants read the qpos0 kinematics
(`xipos`, `subtree_com`, `cdof`) and the inverse joint-space inertia `minv` of the world:

- `subtree_mass`: body_subtreemass = sum of body_mass over the body's subtree.
- `mass_matrix_factor`, `mass_matrix_inverse`: M^-1 of the world from the CSR lower triangle of M, by MuJoCo's
  tree-sparse L^T D L factorisation in float64, then one thread per column.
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
def mass_matrix_factor(
  mask: wp.array[int],
  dof_parent: wp.array[int],
  m_rows: wp.array[int],
  m_cols: wp.array[int],
  m_values: wp.array2d[float],
  # Out:
  factor_out: wp.array3d[wp.float64],
):
  """Launch dim N. M = L^T D L in float64, MuJoCo's tree-sparse factorisation (no fill-in).

  Entry e of M's lower triangle (`m_cols[e] <= m_rows[e]`, the CSR pattern: each dof's row holds its ancestor
  dofs, `dof_parent` [nv], -1 at a root) holds `m_values[world, e]`. `factor_out` [nv, nv, N] receives D on the
  diagonal and the unit lower-triangular L at the (dof, ancestor) entries; no other entry is read or written. The
  leaves are eliminated first, so the work is the sum over dofs of their depth squared, not nv^3. The world is the
  last axis, so the threads of a warp (neighbouring worlds) read and write neighbouring addresses."""
  world = wp.tid()
  if mask[world] == 0:
    return
  for e in range(m_rows.shape[0]):
    factor_out[m_rows[e], m_cols[e], world] = wp.float64(m_values[world, e])
  nv = dof_parent.shape[0]
  for r in range(nv):
    k = nv - 1 - r
    diag = factor_out[k, k, world]
    i = dof_parent[k]
    while i >= 0:
      scale = factor_out[k, i, world] / diag
      j = i
      while j >= 0:
        factor_out[i, j, world] = factor_out[i, j, world] - scale * factor_out[k, j, world]
        j = dof_parent[j]
      factor_out[k, i, world] = scale
      i = dof_parent[i]


@wp.kernel
def mass_matrix_inverse(
  mask: wp.array[int],
  dof_parent: wp.array[int],
  factor: wp.array3d[wp.float64],
  column: wp.array3d[wp.float64],
  # Out:
  minv_out: wp.array3d[float],
):
  """Launch dim (N, nv): column c of M^-1 = L^-1 D^-1 L^-T e_c from `mass_matrix_factor`'s `factor` [nv, nv, N].

  `column` [N, nv, nv] float64 is scratch, entry [world, i, c] for row i of column c, so the threads of one world's
  columns (neighbouring threads) touch neighbouring addresses. Each thread walks only the ancestor chains, the sum
  of the dofs' depths."""
  world, c = wp.tid()
  if mask[world] == 0:
    return
  nv = dof_parent.shape[0]
  for i in range(nv):
    column[world, i, c] = wp.float64(0.0)
  column[world, c, c] = wp.float64(1.0)
  i = c
  while i >= 0:  # L^T x = e_c: only c and its ancestors become non-zero
    x = column[world, i, c]
    j = dof_parent[i]
    while j >= 0:
      column[world, j, c] = column[world, j, c] - factor[i, j, world] * x
      j = dof_parent[j]
    i = dof_parent[i]
  for i in range(nv):
    x = column[world, i, c] / factor[i, i, world]
    j = dof_parent[i]
    while j >= 0:  # L x = y, top-down: every ancestor j < i is final
      x -= factor[i, j, world] * column[world, j, c]
      j = dof_parent[j]
    column[world, i, c] = x
    minv_out[world, i, c] = float(x)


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
