"""Per-world contact filtering: absent design slots never reach the constraint solver, and
heightfield contacts get MuJoCo's distance back.

`install_contact_filter(model, geom_active)` sets `model.callback.contactfilter`, which
mujoco_warp calls after the narrowphase and before `make_constraint`. For every contact the kernel

* clears the CONSTRAINT bit when a geom has `geom_active[world, geom] == 0` (absent slot);
* corrects heightfield contacts (unrotated fields, the only kind our terrains use): mujoco_warp
  4.0.0 raises each prism by the summed margin and inflates the other geom by half of it, so it
  reports `dist = gap - (0.5 + n_z) * margin` and, for separated prisms inside the margin, a
  normal pointing into the ground. The kernel flips such normals, adds the bias back to `dist`,
  moves `pos` to the midpoint of the true gap, and drops contacts that then lie beyond the margin.

The launch size is `naconmax` (fixed), so the filter is CUDA-graph capturable.
"""

from __future__ import annotations

import mujoco
import warp as wp
from mujoco_warp._src.math import make_frame
from mujoco_warp._src.types import ContactType

_CONSTRAINT = wp.constant(int(ContactType.CONSTRAINT))
_HFIELD = wp.constant(int(mujoco.mjtGeom.mjGEOM_HFIELD))


@wp.kernel
def filter_contacts(
  # Model:
  geom_type: wp.array[int],
  # Data in:
  nacon_in: wp.array[int],
  contact_geom_in: wp.array[wp.vec2i],
  contact_worldid_in: wp.array[int],
  contact_includemargin_in: wp.array[float],
  # Filter in:
  geom_active: wp.array2d[int],
  # Data out:
  contact_dist_out: wp.array[float],
  contact_pos_out: wp.array[wp.vec3],
  contact_frame_out: wp.array[wp.mat33],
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
    return
  hfield_first = geom_type[geoms[0]] == _HFIELD
  if hfield_first or geom_type[geoms[1]] == _HFIELD:
    margin = contact_includemargin_in[conid]
    frame = contact_frame_out[conid]
    normal = wp.vec3(frame[0, 0], frame[0, 1], frame[0, 2])
    dist = contact_dist_out[conid]
    if dist > 0.0:
      normal = -normal
      contact_frame_out[conid] = make_frame(normal)
    up = normal  # out of the ground
    if not hfield_first:
      up = -normal
    dist = dist + margin * (0.5 + up[2])
    contact_dist_out[conid] = dist
    contact_pos_out[conid] = contact_pos_out[conid] - 0.5 * margin * (up[2] - 0.5) * up
    if dist >= margin:
      contact_type_out[conid] = contact_type_out[conid] & ~_CONSTRAINT


def install_contact_filter(model, geom_active: wp.array2d) -> None:
  """Install the filter on `model` (a mujoco_warp Model); `geom_active` is [N, ngeom] int32.

  `geom_active` is kept by reference: write it in place to change the mask (graph-safe).
  """

  def _filter(m, d):
    wp.launch(
      filter_contacts,
      dim=d.naconmax,
      inputs=[m.geom_type, d.nacon, d.contact.geom, d.contact.worldid, d.contact.includemargin, geom_active],
      outputs=[d.contact.dist, d.contact.pos, d.contact.frame, d.contact.type],
    )

  model.callback.contactfilter = _filter
