"""The padded superset model of a task and the writer that puts designs into its worlds [16].

`SupersetModel(space, num_worlds)` (a `DesignSpace`) compiles the task's full slot tree once with `mujoco`, puts it
on the Warp device with per-world rows for every field a design changes (`DESIGN_FIELDS`) and
every constant MuJoCo derives from them (`DERIVED_FIELDS`), and installs the per-world contact
filter of absent slots. `write(state, worlds)` and the masked `commit(state, mask)` turn designs
into those rows in place: one masked launch of the analytic geometry (`kernels.body_geometry`) writes
the design fields, and `DesignConstants` recomputes the derived ones for the written worlds with a fixed number of
masked launches (no `set_const`, no synchronisation), and no array is ever replaced.
"""

from __future__ import annotations

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from .design import DesignSpace, DesignState, LimbAttributes
from .design_constants import DesignConstants
from .geometry import BodyGeometry, body_geometry, design_arrays
from .kernels.body_geometry import geometry_kernels
from .kernels.contact_filter import install_contact_filter
from .scenes.mjcf import SceneDesign, scene_mjcf
from .streams import on_torch_stream
from .tasks import TaskSpec

DESIGN_FIELDS = (
  "body_pos",
  "body_ipos",
  "body_iquat",
  "body_mass",
  "body_inertia",
  "geom_size",
  "geom_pos",
  "geom_quat",
  "actuator_gear",
)
"""Model fields a design changes (batched per world). Joint axes, ranges, armature and qpos0 are
fixed per slot, so they stay shared."""
DERIVED_FIELDS = ("body_subtreemass", "body_invweight0", "dof_invweight0", "actuator_acc0", "geom_rbound", "geom_aabb")
"""Model fields MuJoCo's `mj_setConst` derives from the design fields (batched per world)."""
SHARED_FIELDS = (
  "geom_type",
  "geom_contype",
  "geom_conaffinity",
  "geom_condim",
  "jnt_type",
  "jnt_limited",
  "jnt_axis",
  "jnt_range",
  "jnt_qposadr",
  "jnt_dofadr",
  "body_parentid",
  "body_jntadr",
  "body_geomadr",
  "dof_armature",
  "dof_damping",
  "qpos0",
  "actuator_trnid",
  "actuator_ctrlrange",
)
"""Fields that must be identical in every design's compiled slot model (checked by the tests)."""
HOST_ONLY_FIELDS = ("dof_length", "dof_M0", "body_sameframe", "geom_sameframe", "bvh_aabb")
"""Compiled fields that differ between designs but that mujoco_warp does not read (sleeping,
host BVH and frame shortcuts); the superset keeps the full tree's values, which are valid for all."""


def to_scene_design(
  space: DesignSpace, active: torch.Tensor, attrs: LimbAttributes, geom: BodyGeometry, world: int
) -> SceneDesign:
  """Host copy of one world's design (a test/export path, not a hot path)."""
  return SceneDesign(
    active=active[world].cpu().numpy(),
    body_pos=geom.body_pos[world].cpu().numpy(),
    fromto=geom.fromto[world].cpu().numpy(),
    radius=attrs.radius[world].cpu().numpy(),
    gear=attrs.gear[world].cpu().numpy(),
  )


def full_tree_design(space: DesignSpace) -> tuple[torch.Tensor, LimbAttributes]:
  """One design with every slot active, each carrying its depth-1 ancestor's initial limb."""
  state = space.initial(1)
  state.slot_active[:] = True
  return state.slot_active, space.decode(state)


def compile_slot_model(
  space: DesignSpace, active: torch.Tensor | None = None, attrs: LimbAttributes | None = None
) -> mujoco.MjModel:
  """Host-compiled slot model of one design (default: the full tree), absent slots massless."""
  if active is None:
    active, attrs = full_tree_design(space)
  geom = body_geometry(space, active, attrs)
  xml = scene_mjcf(space.spec, space.tree, to_scene_design(space, active, attrs, geom, 0), mode="slot")
  mjm = mujoco.MjModel.from_xml_string(xml)
  absent = ~active[0].cpu().numpy()
  ids = np.array([mjm.body(n).id for n in space.tree.names])
  mjm.body_mass[ids[absent]] = 0.0
  mjm.body_inertia[ids[absent]] = 0.0
  mujoco.mj_setConst(mjm, mujoco.MjData(mjm))
  return mjm


class SupersetModel:
  """One mujoco_warp Model/Data of N worlds over a task's full slot tree.

  Args:
    space: the task's design space (its device is the torch device of every view).
    num_worlds: N.
    nconmax: contacts per world, pooled over the N worlds (default S + 16 for S slots).
    njmax: constraint rows per world (default 8 S + nv: two pyramidal contacts of 4 rows on every
      slot, plus a joint limit per dof). mujoco_warp drops what exceeds either and flags it in
      `data.overflow` (the env reports it as info["physics_overflow"]).

  Attributes:
    mjm: the host MjModel of the full tree; model, data: the device Model/Data (N worlds).
    body_of_slot, geom_of_slot, dof_of_slot, qpos_of_slot, actuator_of_slot: [S] int64 index maps
      into the model (root entries of dof/qpos/actuator are -1).
    geom_active: [N, ngeom] int32 torch view of the contact filter mask.
  """

  def __init__(
    self,
    space: DesignSpace,
    num_worlds: int,
    *,
    nconmax: int | None = None,
    njmax: int | None = None,
  ):
    if num_worlds < 1:
      raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
    self.space = space
    self.spec: TaskSpec = space.spec
    self.num_worlds = num_worlds
    self.wp_device = "cpu" if space.device.type == "cpu" else f"cuda:{space.device.index or 0}"
    self.mjm = compile_slot_model(space)
    mjm, tree = self.mjm, space.tree
    self.body_of_slot = torch.tensor([mjm.body(n).id for n in tree.names], device=space.device)
    self.geom_of_slot = torch.tensor([mjm.geom(f"{n}_geom").id for n in tree.names], device=space.device)
    hinge = [-1] + [mjm.joint(f"{n}_joint").id for n in tree.names[1:]]
    self.dof_of_slot = torch.tensor([-1 if j < 0 else int(mjm.jnt_dofadr[j]) for j in hinge], device=space.device)
    self.qpos_of_slot = torch.tensor([-1 if j < 0 else int(mjm.jnt_qposadr[j]) for j in hinge], device=space.device)
    self.actuator_of_slot = torch.tensor(
      [-1] + [mjm.actuator(f"{n}_joint").id for n in tree.names[1:]], device=space.device
    )
    for name, value in (("nconmax", nconmax), ("njmax", njmax)):
      if value is not None and value < 1:
        raise ValueError(f"{name} must be None (the default) or >= 1, got {value}")
    nconmax = tree.num_slots + 16 if nconmax is None else nconmax
    njmax = 8 * tree.num_slots + mjm.nv if njmax is None else njmax
    batch = dict.fromkeys(DESIGN_FIELDS + DERIVED_FIELDS, num_worlds)
    with wp.ScopedDevice(self.wp_device):
      self.model = mjw.put_model(mjm, batch_sizes=batch)
      self.model.opt.warn_overflow = 0  # no kernel prints: the overflow of each world is in `data.overflow`
      self.data = mjw.make_data(mjm, nworld=num_worlds, nconmax=nconmax, njmax=njmax)
      active = np.ones((num_worlds, mjm.ngeom), dtype=np.int32)
      self._geom_active_wp = wp.array(active, dtype=int)
    install_contact_filter(self.model, self._geom_active_wp)
    self.geom_active = wp.to_torch(self._geom_active_wp)
    self._main = {f: wp.to_torch(getattr(self.model, f)) for f in DESIGN_FIELDS + DERIVED_FIELDS}
    # bodies outside the design tree (Pusher's cube) keep the compiler's constants
    self._constants = DesignConstants(
      mjm, self.model, self.body_of_slot.tolist(), self.geom_of_slot.tolist(), num_worlds, space.device
    )
    _, self._write_kernel = geometry_kernels(self.spec.family, float(self.spec.density))
    int32 = lambda t: wp.from_torch(t.to(torch.int32))  # noqa: E731
    self._slot_maps = [int32(m) for m in (space.parent, self.body_of_slot, self.geom_of_slot, self.actuator_of_slot)]
    self._field_arrays = [wp.from_torch(self._main[f]) for f in DESIGN_FIELDS] + [self._geom_active_wp]
    self._all_worlds = torch.arange(num_worlds, dtype=torch.int32, device=space.device)

  def view(self, field: str) -> torch.Tensor:
    """Zero-copy torch view of a batched model field (e.g. 'body_mass' -> [N, nbody])."""
    return self._main[field]

  def write(self, state: DesignState, worlds: torch.Tensor, *, check: bool = True) -> None:
    """Write the designs of `worlds` into the model, in place, and recompute their constants.

    Args:
      state: designs of all N worlds.
      worlds: [K'] int64 indices of the worlds to write (any count; no duplicates).
      check: validate the designs and attributes first (a host sync).
    """
    if check:
      self._check_worlds(worlds)
    sub = state.select(worlds)
    if check:
      self.space.check_valid(sub)
    self.write_attributes(sub.slot_active, self.space.decode(sub), worlds, check=check)

  def write_attributes(
    self, active: torch.Tensor, attrs: LimbAttributes, worlds: torch.Tensor, *, check: bool = True
  ) -> None:
    """Write designs given as active slots [K', S] and physical attributes into rows `worlds` [K']."""
    if check:
      self._check_attributes(active, attrs, worlds)
    every = torch.ones(worlds.shape[0], dtype=torch.bool, device=self.space.device)
    self._write_design(every, worlds.to(torch.int32), active, attrs)
    mask = torch.zeros(self.num_worlds, dtype=torch.bool, device=self.space.device)
    mask[worlds] = True
    self._constants.update(mask)

  def commit(self, state: DesignState, worlds: torch.Tensor) -> None:
    """Write the designs of the worlds where `worlds` ([N] bool) is true, without synchronising:
    every tensor op and launch has a size fixed by N (see `DesignConstants`)."""
    self._write_design(worlds, self._all_worlds, state.slot_active, self.space.decode(state))
    self._constants.update(worlds)

  def _write_design(
    self, mask: torch.Tensor, target: torch.Tensor, active: torch.Tensor, attrs: LimbAttributes
  ) -> None:
    """One launch: the design fields of designs k with `mask[k]` ([K] bool) into model rows `target[k]` ([K] int32)."""
    if not mask.shape[0]:
      return
    with on_torch_stream(self.space.device):
      wp.launch(
        self._write_kernel,
        dim=(mask.shape[0], self.space.num_slots),
        inputs=[
          wp.from_torch(mask.contiguous()),
          wp.from_torch(target.contiguous()),
          *design_arrays(active, attrs),
          wp.from_torch(attrs.gear.contiguous()),
          *self._slot_maps,
        ],
        outputs=self._field_arrays,
      )

  def _check_worlds(self, worlds: torch.Tensor) -> None:
    if not isinstance(worlds, torch.Tensor) or worlds.dim() != 1 or worlds.dtype != torch.int64:
      raise ValueError(
        f"worlds must be a 1-D int64 tensor, got {getattr(worlds, 'shape', worlds)} "
        f"{getattr(worlds, 'dtype', type(worlds).__name__)}"
      )
    if worlds.device != self.space.device:
      raise ValueError(f"worlds is on {worlds.device}, the model lives on {self.space.device}")
    if worlds.numel() and (worlds.min() < 0 or worlds.max() >= self.num_worlds):
      raise ValueError(f"world indices must be in [0, {self.num_worlds}), got {int(worlds.min())}..{int(worlds.max())}")
    if worlds.unique().numel() != worlds.numel():
      raise ValueError("world indices must not repeat")

  def _check_attributes(self, active: torch.Tensor, attrs: LimbAttributes, worlds: torch.Tensor) -> None:
    s = self.space.num_slots
    if active.dim() != 2 or active.shape[1] != s or active.dtype != torch.bool:
      raise ValueError(f"active must be a [K, {s}] bool tensor, got {list(active.shape)} {active.dtype}")
    if active.shape[0] != worlds.shape[0]:
      raise ValueError(f"{active.shape[0]} designs for {worlds.shape[0]} worlds")
    for t, name in ((active, "active"), (attrs.offset, "offset")):
      if t.device != self.space.device:
        raise ValueError(f"{name} is on {t.device}, the model's designs live on {self.space.device}")
    self._check_worlds(worlds)
    bounds = self.spec.bounds
    a0, a1 = self.spec.plane_axes
    limbs = active.clone()
    limbs[:, 0] = False
    checks = [
      ("gear", attrs.gear, bounds.gear, limbs),
      ("radius", attrs.radius, bounds.radius, limbs),
      ("ext_start", attrs.ext_start, bounds.ext_start, limbs),
      ("offset", attrs.offset[..., a0], bounds.offset, limbs),
      ("offset", attrs.offset[..., a1], bounds.offset, limbs),
    ]
    if self.spec.family != "3d":
      root = torch.zeros_like(active)
      root[:, 0] = True
      checks += [
        ("root radius", attrs.radius, bounds.radius, root),
        ("root ext_start", attrs.ext_start, bounds.ext_start, root),
        ("root offset", attrs.offset[..., a0], bounds.offset, root),
        ("root offset", attrs.offset[..., a1], bounds.offset, root),
      ]
    for name, value, (lo, hi), where in checks:
      bad = where & (~torch.isfinite(value) | (value < lo) | (value > hi))
      if bad.any():
        w, s = (int(i) for i in torch.nonzero(bad)[0])
        raise ValueError(
          f"{name} {float(value[w, s]):.6g} of design {w}, slot {s} ({self.space.tree.names[s]}) "
          f"is outside [{lo}, {hi}]"
        )
