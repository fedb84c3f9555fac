"""The RAE's data: morphology vectors of designs and a data set of random valid designs [13.1, 13.7].

A design's morphology vector M^vec holds one row m_u of D_M = 12 numbers per slot, read from the
analytic model geometry (`gecode_warp.geometry`, the same values the superset model receives):

  body_pos (3, parent frame) | body_iquat (4, w x y z) | body_ipos (3) | capsule radius (1) | gear latent (1)

`jnt_pos` is identically 0 in this benchmark [13.1] and is left out. Absent slots are all zeros and
marked by the presence mask chi. Slots keep the slot-tree order (breadth-first by path [16]).
"""

from __future__ import annotations

import torch

from ..design import DesignSpace, DesignState
from ..geometry import body_geometry
from .trees import pairwise_tree_edit_distance, topology_classes, topology_codes

MORPH_DIM = 12
"""D_M: numbers per slot of the morphology vector."""


def morphology_vectors(space: DesignSpace, state: DesignState) -> tuple[torch.Tensor, torch.Tensor]:
  """Morphology vectors of N designs.

  Args:
    space: the task's design space.
    state: N designs on `space.device`.

  Returns:
    (vec [N, S, 12] float32, presence [N, S] bool), both on `space.device`; vec is 0 where not present.
  """
  active = state.slot_active
  geo = body_geometry(space, active, space.decode(state))
  vec = torch.cat([geo.body_pos, geo.iquat, geo.ipos, geo.geom_size[..., :1], state.latent[..., 2:3]], -1)
  return torch.where(active[..., None], vec, 0.0).to(torch.float32), active.clone()


class TreeDistanceTable:
  """Tree-edit distances between all pairs of topology classes, computed once on the host and kept on the device.

  The table is built by `pairwise_tree_edit_distance`'s Warp kernel on the CPU device, so no GPU is needed.

  Args:
    class_codes: K canonical codes, one per class id 0..K-1.
    device: where the table is kept.

  Attributes:
    table: [K, K] float32 distances on `device`.
  """

  def __init__(self, class_codes: list[str], device: torch.device | str = "cpu"):
    self.table = torch.as_tensor(pairwise_tree_edit_distance(class_codes), dtype=torch.float32, device=device)

  def lookup(self, class_a: torch.Tensor, class_b: torch.Tensor) -> torch.Tensor:
    """[A, C] float32 distances between classes `class_a` [A] and `class_b` [C] (int64, on the table's device)."""
    return self.table[class_a[:, None], class_b[None, :]]


class MorphologyDataset:
  """`size` random valid designs of one task (`DesignSpace.random`, the RAE recipe [13.7]) and their targets.

  Designs are generated on `space.device` in chunks of `chunk` worlds, so only the float32 vectors
  of the whole set are ever held at once.

  Attributes:
    vec: [N, S, 12] float32 morphology vectors; presence: [N, S] bool (chi); slot_active: [N, S] bool
      (equal to presence, kept under the design's name), all on `space.device`.
    classes: [N] int64 topology class ids 0..K-1 on the device (equal iff the trees are isomorphic).
    codes: N canonical tree codes (host list of str), codes[i] names classes[i].
    class_codes: K canonical codes, one per class id.
    distances: the class-level tree-edit distance table (on the device) used by the tree metric loss and the
      Spearman metric.
  """

  def __init__(self, space: DesignSpace, size: int, generator: torch.Generator | None = None, chunk: int = 16384):
    if size < 2:
      raise ValueError(f"size must be >= 2 designs, got {size}")
    vecs, actives = [], []
    for start in range(0, size, chunk):
      state = space.random(min(chunk, size - start), generator)
      vec, active = morphology_vectors(space, state)
      vecs.append(vec)
      actives.append(active)
    self.vec = torch.cat(vecs)
    self.slot_active = torch.cat(actives)
    self.presence = self.slot_active
    self.classes = topology_classes(space, self.slot_active)
    self.codes = topology_codes(space, self.slot_active)
    num_classes = int(self.classes.max()) + 1
    order = torch.arange(size, device=self.classes.device)
    first = torch.full((num_classes,), size, dtype=torch.int64, device=self.classes.device)
    first = first.scatter_reduce(0, self.classes, order, reduce="amin").tolist()
    self.class_codes = [self.codes[i] for i in first]
    self.distances = TreeDistanceTable(self.class_codes, self.classes.device)

  def __len__(self) -> int:
    return self.vec.shape[0]

  @property
  def num_classes(self) -> int:
    return len(self.class_codes)
