"""`DesignConstants`: the model constants derived from committed designs, recomputed in place.

`mujoco_warp.set_const` recomputes every world with ~750 launches per call (a loop over dofs,
bodies x 6 Jacobian rows and actuators, each with a triangular solve), which costs more than an env
step's physics at 4096 worlds. A design only changes the constants named in
`superset.DERIVED_FIELDS`, and these follow from the qpos0 kinematics and the inverse joint-space
inertia, so `update(mask)` computes them directly with a fixed number of launches:

1. body_subtreemass and the geom bounds from the design fields (masked Warp kernels);
2. `mujoco_warp.kinematics`, `com_pos` and `crb` at qpos0 on a constants-only Data of N worlds;
3. M^-1 in float64 from the CSR mass matrix (masked Warp kernels: MuJoCo's tree-sparse L^T D L factorisation, one
   thread per world, then one thread per column of M^-1);
4. body_invweight0, dof_invweight0 and actuator_acc0 from M^-1 (masked Warp kernels).

Every launch and tensor op has a size fixed by N, none synchronises, and only worlds where `mask`
is set are written. The definitions are MuJoCo's `mj_setConst` (see `kernels/design_constants.py`).
"""

from __future__ import annotations

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from .kernels import design_constants as k


class DesignConstants:
  """Recomputes the design-derived constants of a batched mujoco_warp model for masked worlds.

  Args:
    mjm: the host model the device model was put from.
    model: the device Model (N worlds; design and derived fields batched per world).
    bodies: [B] ids of the bodies a design can change (the robot's).
    geoms: [G] ids of the geoms a design can change (sphere, capsule or box).
    num_worlds: N.
    device: torch device of the model.
  """

  def __init__(
    self,
    mjm: mujoco.MjModel,
    model: mjw.Model,
    bodies: list[int],
    geoms: list[int],
    num_worlds: int,
    device: torch.device,
  ):
    bad = [
      int(mjm.geom_type[g]) for g in geoms if int(mjm.geom_type[g]) not in (k.GEOM_SPHERE, k.GEOM_CAPSULE, k.GEOM_BOX)
    ]
    if bad:
      raise ValueError(f"designed geoms must be spheres, capsules or boxes, got geom types {bad}")
    if (mjm.actuator_trntype != int(mujoco.mjtTrn.mjTRN_JOINT)).any():
      raise ValueError(f"actuators must drive joints, got transmission types {mjm.actuator_trntype.tolist()}")
    hinge_like = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    driven = [int(mjm.jnt_type[j]) for j in mjm.actuator_trnid[:, 0]]
    if any(t not in hinge_like for t in driven):
      raise ValueError(f"actuators must drive hinge or slide joints, got joint types {driven}")
    self.model, self.num_worlds, self.device = model, num_worlds, device
    self.nv = mjm.nv
    self.wp_device = model.body_mass.device
    with wp.ScopedDevice(self.wp_device):
      self.data = mjw.make_data(mjm, nworld=num_worlds, nconmax=1, njmax=1)  # qpos = qpos0 throughout
    self._mask = torch.zeros(num_worlds, dtype=torch.int32, device=device)
    ints = lambda a: wp.array(np.asarray(a, dtype=np.int32), dtype=int, device=self.wp_device)  # noqa: E731
    rows = np.repeat(np.arange(mjm.nv), mjm.M_rownnz)
    self._m_rows, self._m_cols = ints(rows), ints(mjm.M_colind[: len(rows)])
    self._dof_parent = ints(mjm.dof_parentid)
    self._factor = wp.zeros((mjm.nv, mjm.nv, num_worlds), dtype=wp.float64, device=self.wp_device)
    self._column = wp.zeros((num_worlds, mjm.nv, mjm.nv), dtype=wp.float64, device=self.wp_device)
    self._minv = wp.zeros((num_worlds, mjm.nv, mjm.nv), dtype=float, device=self.wp_device)
    self._bodies, self._geoms = ints(bodies), ints(geoms)
    self._body_dofs = ints(_body_dofs(mjm, bodies))
    self._dof_group = ints(_dof_groups(mjm))
    self._actuator_dof = ints(mjm.jnt_dofadr[mjm.actuator_trnid[:, 0]] if mjm.nu else np.zeros(0))
    self._wp_mask = wp.from_torch(self._mask)

  def update(self, mask: torch.Tensor) -> None:
    """Recompute the derived constants of the worlds where `mask` ([N] bool) is true."""
    m, d, n = self.model, self.data, self.num_worlds
    self._mask.copy_(mask)
    wm, minv = self._wp_mask, self._minv
    with wp.ScopedDevice(self.wp_device):
      wp.launch(
        k.subtree_mass, dim=(n, m.nbody), inputs=[wm, m.body_subtreenum, m.body_mass], outputs=[m.body_subtreemass]
      )
      wp.launch(
        k.geom_bounds,
        dim=(n, self._geoms.shape[0]),
        inputs=[wm, self._geoms, m.geom_type, m.geom_size],
        outputs=[m.geom_rbound, m.geom_aabb],
      )
      mjw.kinematics(m, d)
      mjw.com_pos(m, d)
      mjw.crb(m, d)
      wp.launch(
        k.mass_matrix_factor,
        dim=n,
        inputs=[wm, self._dof_parent, self._m_rows, self._m_cols, d.M],
        outputs=[self._factor],
      )
      wp.launch(
        k.mass_matrix_inverse,
        dim=(n, self.nv),
        inputs=[wm, self._dof_parent, self._factor, self._column],
        outputs=[minv],
      )
      wp.launch(
        k.body_invweight0,
        dim=(n, self._bodies.shape[0]),
        inputs=[wm, self._bodies, m.body_rootid, self._body_dofs, d.xipos, d.subtree_com, d.cdof, minv],
        outputs=[m.body_invweight0],
      )
      wp.launch(k.dof_invweight0, dim=(n, self.nv), inputs=[wm, self._dof_group, minv], outputs=[m.dof_invweight0])
      if self._actuator_dof.shape[0]:
        wp.launch(
          k.actuator_acc0,
          dim=(n, self._actuator_dof.shape[0]),
          inputs=[wm, self._actuator_dof, m.actuator_gear, minv],
          outputs=[m.actuator_acc0],
        )


def _body_dofs(mjm: mujoco.MjModel, bodies: list[int]) -> np.ndarray:
  """[B, C] dofs that move each body (its own and its ancestors'), -1 padded."""
  chains = []
  for b in bodies:
    dofs = [d for d in range(mjm.nv) if _is_ancestor(mjm, int(mjm.dof_bodyid[d]), b)]
    chains.append(dofs)
  width = max(1, max(len(c) for c in chains))
  return np.array([c + [-1] * (width - len(c)) for c in chains], dtype=np.int32)


def _is_ancestor(mjm: mujoco.MjModel, a: int, b: int) -> bool:
  while b > 0:
    if b == a:
      return True
    b = int(mjm.body_parentid[b])
  return False


def _dof_groups(mjm: mujoco.MjModel) -> np.ndarray:
  """[nv, 3] dofs whose M^-1 diagonal is averaged into each dof's invweight (-1 padded)."""
  groups = np.full((mjm.nv, 3), -1, dtype=np.int32)
  for j in range(mjm.njnt):
    adr, kind = int(mjm.jnt_dofadr[j]), int(mjm.jnt_type[j])
    if kind == int(mujoco.mjtJoint.mjJNT_FREE):
      spans = [(adr, 3), (adr + 3, 3)]
    elif kind == int(mujoco.mjtJoint.mjJNT_BALL):
      spans = [(adr, 3)]
    else:
      spans = [(adr, 1)]
    for start, size in spans:
      groups[start : start + size, :size] = np.arange(start, start + size)
  return groups
