"""Batched morphology state and the spec's design operations, on the device, in torch.

A `DesignState` holds N worlds' designs over the task's slot tree (S slots): which slots are
active, their attribute latents and their creation order. `DesignSpace` applies topology and
attribute actions to all (or a masked subset of) worlds at once, with no host round-trip and no
Python loop over worlds or limbs (the only loop is over the <= 3 depth levels of the tree).

Rows: every per-limb tensor a policy sees is in *creation order* [4.4]: row 0 is the root, then
the bodies in the order they were created; rows past a world's limb count are padding. L = S.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .slots import SlotTree, slot_tree
from .tasks import TaskSpec, get_task

_BIG = torch.iinfo(torch.int64).max


@dataclass
class DesignState:
  """Designs of N worlds over S slots (all tensors on one device).

  Attributes:
    slot_active: [N, S] bool, the slot holds a body.
    latent: [N, S, 5] float64, attribute latents in [-1, 1] (pads read 0) [5].
    birth: [N, S] int64, creation-order key of active slots (smaller = created earlier).
    next_birth: [N] int64, the key base of bodies created by the next topology step.
  """

  slot_active: torch.Tensor
  latent: torch.Tensor
  birth: torch.Tensor
  next_birth: torch.Tensor

  @property
  def num_worlds(self) -> int:
    return self.slot_active.shape[0]

  def clone(self) -> DesignState:
    return DesignState(self.slot_active.clone(), self.latent.clone(), self.birth.clone(), self.next_birth.clone())

  def select(self, worlds: torch.Tensor) -> DesignState:
    """The designs of `worlds` ([K] int64 indices), as a new state of K worlds."""
    return DesignState(self.slot_active[worlds], self.latent[worlds], self.birth[worlds], self.next_birth[worlds])


@dataclass
class LimbAttributes:
  """Decoded physical attributes per slot (float64, on the device).

  Attributes:
    offset: [N, S, 3] bone offset o_b in world axes (out-of-plane component 0).
    gear: [N, S] motor gear (0 for the root).
    radius: [N, S] capsule radius (3D root: the sphere radius).
    ext_start: [N, S] backward capsule extension past the joint.
  """

  offset: torch.Tensor
  gear: torch.Tensor
  radius: torch.Tensor
  ext_start: torch.Tensor


def latent_to_unit(latent: torch.Tensor) -> torch.Tensor:
  """n = sin(pi/2 p): latent p to the normalised value n in [-1, 1] [5.2]."""
  return torch.sin(0.5 * math.pi * latent)


def unit_to_latent(unit: torch.Tensor) -> torch.Tensor:
  """p = 2/pi arcsin(clip(n, -1, 1)) [5.2]."""
  return (2.0 / math.pi) * torch.arcsin(unit.clamp(-1.0, 1.0))


class DesignSpace:
  """The design grammar of one task, with its static slot tables on `device`.

  Args:
    task: task name or spec.
    device: torch device for every tensor this object makes.
  """

  def __init__(self, task: str | TaskSpec, device: torch.device | str = "cpu"):
    self.spec = get_task(task) if isinstance(task, str) else task
    self.tree: SlotTree = slot_tree(self.spec)
    self.device = torch.device(device)
    spec, tree, dev = self.spec, self.tree, self.device
    S = self.num_slots = tree.num_slots
    self.parent = torch.as_tensor(tree.parent, device=dev)
    self.depth = torch.as_tensor(tree.depth, device=dev)
    self.rank = torch.as_tensor(tree.rank, device=dev)
    self.path_index = torch.as_tensor(tree.path_index, device=dev)
    self.children = torch.as_tensor(tree.children, device=dev)
    self.child_valid = self.children >= 0
    self.children_or_self = torch.where(self.child_valid, self.children, torch.arange(S, device=dev)[:, None])
    # siblings of each slot that rank before it: [S, C] columns of children[parent[s]]
    sib = self.children[self.parent.clamp(min=0)]
    cols = torch.arange(tree.max_fanout, device=dev)
    self.sib_slots = torch.where(sib >= 0, sib, 0)
    self.earlier_sib = (sib >= 0) & (cols[None, :] < (self.rank - 1)[:, None]) & (self.parent >= 0)[:, None]
    self.levels = [torch.nonzero(self.depth == d).flatten() for d in range(1, spec.max_depth)]
    self.can_add = (self.depth >= 1) & (self.depth <= spec.max_depth - 2)
    self.can_remove = self.depth >= 2
    bounds = torch.tensor(spec.bounds.as_rows(), dtype=torch.float64, device=dev)  # [5, 2]
    self.lower = bounds[:, 0].expand(S, 5).clone()
    self.upper = bounds[:, 1].expand(S, 5).clone()
    # latent_update [S, 5]: the action moves this latent; pads (and a frozen torso offset) never move
    update = torch.ones(S, 5, dtype=torch.bool, device=dev)
    update[0, 2] = False
    if spec.family == "3d":
      update[0, 3:] = False
    elif not spec.design_root_offset:
      update[0, :2] = False
    self.latent_update = update
    self.latent_pad = torch.zeros(S, 5, dtype=torch.bool, device=dev)
    self.latent_pad[0, 2] = True
    if spec.family == "3d":
      self.latent_pad[0, 3:] = True
    self.initial_latent = self._initial_latents()
    initial = torch.as_tensor(self.tree.initial_slots, device=device)
    self._initial_active = torch.zeros(self.num_slots, dtype=torch.bool, device=device)
    self._initial_active[initial] = True
    self._initial_birth = torch.full((self.num_slots,), _BIG, dtype=torch.int64, device=device)
    self._initial_birth[initial] = torch.arange(len(initial), device=device)

  # ----------------------------------------------------------------------------------- encoding
  def encode(self, values: torch.Tensor) -> torch.Tensor:
    """Latents [..., S, 5] of physical values [..., S, 5] (offset_0, offset_1, gear, radius, ext)."""
    unit = 2.0 * (values - self.lower) / (self.upper - self.lower) - 1.0
    return torch.where(self.latent_pad, 0.0, unit_to_latent(unit))

  def decode_values(self, latent: torch.Tensor) -> torch.Tensor:
    """Physical values [..., S, 5] of latents [..., S, 5] (pads decode to 0)."""
    value = self.lower + 0.5 * (latent_to_unit(latent) + 1.0) * (self.upper - self.lower)
    return torch.where(self.latent_pad, 0.0, value)

  def _initial_latents(self) -> torch.Tensor:
    """[S, 5]: each slot carries its depth-1 ancestor's initial values [4.3] (root: its own)."""
    spec, tree = self.spec, self.tree
    a0, a1 = spec.plane_axes
    values = torch.zeros(tree.num_slots, 5, dtype=torch.float64, device=self.device)
    per_initial = {}
    for limb, slot in zip(spec.initial, tree.initial_slots, strict=False):
      per_initial[int(slot)] = (limb.offset[a0], limb.offset[a1], limb.gear, limb.radius, limb.ext_start)
    for s in range(tree.num_slots):
      values[s] = torch.tensor(per_initial[int(tree.ancestor1[s])], dtype=torch.float64)
    return self.encode(values)

  # ------------------------------------------------------------------------------------ states
  def random(self, num_worlds: int, generator: torch.Generator | None = None) -> DesignState:
    """Random valid designs: the spec's episode with uniform topology classes on every row and
    attribute deltas uniform in [-1, 1] (the RAE's data recipe [13.7])."""
    state = self.initial(num_worlds)
    S, dev = self.num_slots, self.device
    for _ in range(self.spec.num_topology_steps):
      classes = torch.randint(0, 3, (num_worlds, S), generator=generator, device=dev)
      state = self.apply_topology(state, classes)
    for _ in range(self.spec.num_attribute_steps):
      delta = 2.0 * torch.rand(num_worlds, S, 5, generator=generator, dtype=torch.float64, device=dev) - 1.0
      state = self.apply_attributes(state, delta)
    return state

  def initial(self, num_worlds: int) -> DesignState:
    """N copies of the task's initial design, creation keys 0..n0-1 in the initial order."""
    S, dev = self.num_slots, self.device
    active = self._initial_active.expand(num_worlds, S).clone()
    birth = self._initial_birth.expand(num_worlds, S).clone()
    latent = self.initial_latent.expand(num_worlds, S, 5).clone()
    next_birth = torch.full((num_worlds,), len(self.tree.initial_slots), dtype=torch.int64, device=dev)
    return DesignState(active, latent, birth, next_birth)

  def reset_worlds(self, state: DesignState, worlds: torch.Tensor) -> None:
    """In place: worlds where `worlds` ([N] bool) is true go back to the initial design."""
    init = self.initial(1)
    m = worlds[:, None]
    state.slot_active.copy_(torch.where(m, init.slot_active, state.slot_active))
    state.latent.copy_(torch.where(m[..., None], init.latent, state.latent))
    state.birth.copy_(torch.where(m, init.birth, state.birth))
    state.next_birth.copy_(torch.where(worlds, init.next_birth, state.next_birth))

  def limb_rows(self, state: DesignState) -> tuple[torch.Tensor, torch.Tensor]:
    """Creation-order rows: (slot_of_row [N, L] int64, limb_valid [N, L] bool), L = S.

    Padding rows (past each world's limb count) point at slot 0 and are invalid.
    """
    key = torch.where(state.slot_active, state.birth, _BIG)
    order = torch.argsort(key, dim=1, stable=True)
    valid = torch.arange(self.num_slots, device=self.device)[None, :] < state.slot_active.sum(1, keepdim=True)
    return torch.where(valid, order, 0), valid

  def row_of_slot(self, state: DesignState) -> torch.Tensor:
    """[N, S] int64: the creation-order row of every active slot (junk for inactive slots)."""
    key = torch.where(state.slot_active, state.birth, _BIG)
    order = torch.argsort(key, dim=1, stable=True)
    rows = torch.empty_like(order)
    rows.scatter_(1, order, torch.arange(self.num_slots, device=self.device).expand_as(order))
    return rows

  def rows_to_slots(self, state: DesignState, row_values: torch.Tensor) -> torch.Tensor:
    """Reorder per-row values [N, L, ...] (creation order) to per-slot values [N, S, ...]."""
    rows = self.row_of_slot(state)
    index = rows.reshape(rows.shape + (1,) * (row_values.dim() - 2)).expand(rows.shape + row_values.shape[2:])
    return torch.gather(row_values, 1, index)

  def num_children(self, active: torch.Tensor) -> torch.Tensor:
    """[N, S] int64 child count of every slot."""
    return (active[:, self.children_or_self] & self.child_valid).sum(-1)

  # ------------------------------------------------------------------------------- topology [4]
  def apply_topology(
    self, state: DesignState, actions: torch.Tensor, worlds: torch.Tensor | None = None
  ) -> DesignState:
    """One simultaneous topology step [4.2]; returns the new state (the input is unchanged).

    Args:
      state: the designs before the step.
      actions: [N, L] integer classes per creation-order row: 0 no-op, 1 add a child, 2 remove.
        Rows past a world's limb count, and any value other than 1 or 2, do nothing.
      worlds: optional [N] bool; worlds where it is false are returned unchanged.
    """
    self._check_rows(state, actions, (), "actions")
    S, dev = self.num_slots, self.device
    act = self.rows_to_slots(state, actions.to(torch.int64))
    active = state.slot_active
    nchild = self.num_children(active)
    add = active & (act == 1) & self.can_add & (nchild < self.spec.max_children)
    remove = active & (act == 2) & self.can_remove & (nchild == 0)
    if worlds is not None:
      add &= worlds[:, None]
      remove &= worlds[:, None]
    survive = active & ~remove
    # surviving children close ranks; each survivor's new 0-based rank among its siblings
    new_rank = (survive[:, self.sib_slots] & self.earlier_sib).sum(-1)
    n_surv_children = (survive[:, self.children_or_self] & self.child_valid).sum(-1)
    dest = torch.arange(S, device=dev).expand(state.num_worlds, S).clone()
    children_flat = self.children.clamp(min=0)
    for level in self.levels:  # parents before children
      parent_dest = dest[:, self.parent[level]]
      rank = new_rank[:, level].clamp(max=self.tree.max_fanout - 1)
      dest[:, level] = children_flat[parent_dest, rank]
    # a new child takes the next free rank under its parent's new slot
    add_rank = n_surv_children.clamp(max=self.tree.max_fanout - 1)
    add_dest = children_flat[dest, add_rank]
    rows = self.row_of_slot(state)
    dummy = S  # scatter target of everything that does not land
    new_active = torch.zeros(state.num_worlds, S + 1, dtype=torch.bool, device=dev)
    new_latent = self.initial_latent.expand(state.num_worlds, S, 5)
    new_latent = torch.cat([new_latent, new_latent[:, :1]], 1).clone()
    new_birth = torch.full((state.num_worlds, S + 1), _BIG, dtype=torch.int64, device=dev)
    src = torch.where(survive, dest, dummy)
    new_active.scatter_(1, src, survive)
    new_latent.scatter_(1, src[..., None].expand(-1, -1, 5), state.latent)
    new_birth.scatter_(1, src, state.birth)
    add_src = torch.where(add, add_dest, dummy)
    new_active.scatter_(1, add_src, add)  # non-adding rows only write the dummy column
    new_latent.scatter_(1, add_src[..., None].expand(-1, -1, 5), state.latent)
    new_birth.scatter_(1, add_src, state.next_birth[:, None] + rows)
    next_birth = state.next_birth + (S if worlds is None else worlds.to(torch.int64) * S)
    return DesignState(new_active[:, :S], new_latent[:, :S], new_birth[:, :S], next_birth)

  # ------------------------------------------------------------------------------ attributes [5]
  def apply_attributes(
    self, state: DesignState, actions: torch.Tensor, worlds: torch.Tensor | None = None
  ) -> DesignState:
    """The attribute step [5.2]: p' = p + a, stored re-projected as 2/pi asin(sin(pi/2 p')).

    Args:
      state: the designs before the step.
      actions: [N, L, 5] float deltas per creation-order row; padding rows, pad slots and
        (with `design_root_offset=False`) the torso offset ignore theirs.
      worlds: optional [N] bool; worlds where it is false are returned unchanged.
    """
    self._check_rows(state, actions, (5,), "actions")
    delta = self.rows_to_slots(state, actions.to(torch.float64))
    mask = self.latent_update & state.slot_active[..., None]
    if worlds is not None:
      mask = mask & worlds[:, None, None]
    moved = unit_to_latent(latent_to_unit(state.latent + delta))
    return DesignState(
      state.slot_active.clone(), torch.where(mask, moved, state.latent), state.birth.clone(), state.next_birth.clone()
    )

  def decode(self, state: DesignState) -> LimbAttributes:
    """Physical attributes per slot [5.2]; a designed offset decoding to exactly 0 gets 1e-8 in x."""
    values = self.decode_values(state.latent)
    a0, a1 = self.spec.plane_axes
    o0, o1 = values[..., 0], values[..., 1]
    o0 = torch.where((o0 == 0.0) & (o1 == 0.0), 1e-8, o0)
    offset = torch.zeros(values.shape[:-1] + (3,), dtype=torch.float64, device=self.device)
    offset[..., a0] = o0
    offset[..., a1] = o1
    if self.spec.family == "3d":
      offset[:, 0] = 0.0
    radius = values[..., 3].clone()
    if self.spec.family == "3d":
      radius[:, 0] = self.spec.root_sphere_radius
    return LimbAttributes(offset=offset, gear=values[..., 2], radius=radius, ext_start=values[..., 4])

  # --------------------------------------------------------------------------------- checking
  def _check_rows(self, state: DesignState, tensor: torch.Tensor, trailing: tuple[int, ...], name: str) -> None:
    expected = (state.num_worlds, self.num_slots) + trailing
    if not isinstance(tensor, torch.Tensor):
      raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tuple(tensor.shape) != expected:
      raise ValueError(
        f"{name} must have shape {list(expected)} [N, L{', 5' if trailing else ''}], got {list(tensor.shape)}"
      )
    if tensor.device != state.slot_active.device:
      raise ValueError(f"{name} is on {tensor.device}, the designs are on {state.slot_active.device}")

  def check_valid(self, state: DesignState) -> None:
    """Raise ValueError if any world's design breaks a tree invariant (host sync; tests/debug).

    Invariants: root active; every active slot's parent active; sibling ranks compact; latents
    finite and in [-1, 1]; pads 0; creation keys of a parent below its children's.
    """
    active = state.slot_active
    bad = {}
    bad["root inactive"] = ~active[:, 0]
    parent_active = active[:, self.parent.clamp(min=0)]
    bad["active slot with an inactive parent"] = (active & ~parent_active)[:, 1:].any(1)
    earlier_active = (active[:, self.sib_slots] | ~self.earlier_sib).all(-1)
    bad["sibling ranks not compact"] = (active & ~earlier_active).any(1)
    lat = state.latent
    bad["latent not finite or outside [-1, 1]"] = (~torch.isfinite(lat) | (lat.abs() > 1.0 + 1e-12)).flatten(1).any(1)
    bad["pad latent not 0"] = (self.latent_pad & (lat != 0.0)).flatten(1).any(1)
    parent_birth = state.birth[:, self.parent.clamp(min=0)]
    bad["child created before its parent"] = (active & (parent_birth >= state.birth))[:, 1:].any(1)
    counts = active.sum(1)
    bad[f"more than {self.spec.body_limit} bodies"] = counts > self.spec.body_limit
    for what, worlds in bad.items():
      if worlds.any():
        ids = torch.nonzero(worlds).flatten()[:8].tolist()
        raise ValueError(f"invalid design in worlds {ids}: {what}")
