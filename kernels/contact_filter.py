"""Per-world contact masking: absent design slots never reach the constraint solver.

`install_contact_filter(model, geom_active)` sets `model.callback.contactfilter`, which
mujoco_warp calls after the narrowphase and before `make_constraint`. The kernel clears the
CONSTRAINT bit of every contact that touches a geom with `geom_active[world, geom] == 0`.
The launch size is `naconmax` (fixed), so it is CUDA-graph capturable.
"""

from __future__ import annotations

import warp as wp
from mujoco_warp._src.types import ContactType

_CONSTRAINT = int(ContactType.CONSTRAINT)


@wp.kernel
def mask_absent_contacts(
  # Data in:
  nacon_in: wp.array[int],
  contact_geom_in: wp.array[wp.vec2i],
  contact_worldid_in: wp.array[int],
  # Filter in:
  geom_active: wp.array2d[int],
  # Data out:
  contact_type_out: wp.array[int],
):
  """geom_active: [N, ngeom] int32, 1 where the geom may collide in that world."""
  conid = wp.tid()
  if conid >= nacon_in[0]:
    return
  geoms = contact_geom_in[conid]
  worldid = contact_worldid_in[conid]
  if geoms[0] < 0 or geoms[1] < 0:
    return
  if geom_active[worldid, geoms[0]] == 0 or geom_active[worldid, geoms[1]] == 0:
    contact_type_out[conid] = contact_type_out[conid] & ~_CONSTRAINT


def install_contact_filter(model, geom_active: wp.array2d) -> None:
  """Make `model` (a mujoco_warp Model) drop contacts of geoms that `geom_active` marks 0.

  `geom_active` is kept by reference: write it in place to change the mask (graph-safe).
  """

  def _filter(m, d):
    wp.launch(
      mask_absent_contacts,
      dim=d.naconmax,
      inputs=[d.nacon, d.contact.geom, d.contact.worldid, geom_active],
      outputs=[d.contact.type],
    )

  model.callback.contactfilter = _filter
