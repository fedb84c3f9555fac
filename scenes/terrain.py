"""Procedural ground MJCF for the benchmark terrains (spec §7.1-7.2, §9.1, §9.2).

Every terrain is built from numpy column data; heightfields are written inline
through ``<hfield elevation="...">``, so no image files are needed.

MuJoCo facts this module relies on (checked by ``tests/test_terrain.py``):

* hfield ``size`` is ``(radius_x, radius_y, elevation_z, base_z)``; the surface
  is at ``geom_z + elevation_z * h`` and the base box reaches ``geom_z - base_z``.
* The compiler min-max rescales ``elevation`` data to ``[0, 1]``. The column
  levels below all contain 0 and their maximum, so the raw integer levels are
  written and MuJoCo turns them into ``h = level / max_level``.
* Columns run along +x: column ``c`` of an ``ncol`` field of radius ``r_x``
  centred at ``x_f`` lies at ``x_f - r_x + c * 2 r_x / (ncol - 1)``. Rows run
  along y, but the first row of ``elevation`` lands at ``y = +radius_y`` (rows
  are flipped); this does not matter here because all rows are identical.
* The surface is linear between columns (MuJoCo triangulates the grid), so any
  row count >= 2 gives the same surface; ``HFIELD_ROWS`` rows are used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TERRAINS = ("plane", "gap", "stairs", "stairs_hard")

HFIELD_ROWS = 2
"""Rows (along y) of every heightfield; all rows are identical."""

GAP_NCOL = 496
GAP_MAX_LEVEL = 246
GAP_CENTRES_X = (17.0, 81.0)  # m
GAP_BASE_Z = -1.5  # m, z of level 0
GAP_HALF_SIZE = 32.0  # m, in x and y
GAP_ELEVATION = 2.0  # m per unit normalised height
GAP_BASE_DEPTH = 0.1  # m

# §9.1 table: (rising edge {col: k}, plateau cols [first, last], falling edge {col: k}).
_GAP_PLATFORMS = (
  ({6: 28}, (7, 23), {24: 46}),
  ({31: 55}, (32, 47), {48: 245, 49: 17}),
  ({56: 98}, (57, 72), {73: 229}),
  ({81: 139}, (82, 97), {98: 203}),
  ({106: 176}, (107, 122), {123: 170}),
  ({131: 207}, (132, 147), {148: 132}),
  ({156: 232}, (157, 172), {173: 90}),
  ({180: 22}, (181, 197), {198: 50}),
  ({205: 50}, (206, 222), {223: 22}),
  ({230: 85}, (231, 246), {247: 233}),
  ({255: 128}, (256, 271), {272: 210}),
  ({280: 168}, (281, 296), {297: 180}),
  ({305: 201}, (306, 321), {322: 139}),
  ({330: 227}, (331, 346), {347: 98}),
  ({354: 13, 355: 244}, (356, 371), {372: 58}),
  ({379: 43}, (380, 396), {397: 31}),
  ({404: 74}, (405, 420), {421: 238}),
  ({429: 118}, (430, 445), {446: 215}),
  ({454: 158}, (455, 470), {471: 186}),
  ({479: 192}, (480, 495), {}),
)

STAIRS_NCOL = 512
STAIRS_MAX_LEVEL = 50
STAIRS_HALF_X = 51.0  # m
STAIRS_BASE_DEPTH = 0.125  # m
# kind -> (y half-width [m], elevation scale [m], flights as (centre x_f, base z_f) [m]).
_STAIRS = {
  "stairs": (30.0, 20.0, ((51.5, -0.005), (151.3, 20.0))),
  "stairs_hard": (
    100.0,
    40.0,
    ((51.5, -0.005), (151.3, 40.0), (251.1, 80.005), (350.9, 120.01)),
  ),
}


def gap_column_levels() -> np.ndarray:
  """Integer levels ``k_c`` of the gap heightfield columns (§9.1).

  Returns:
      ``[496]`` int array in ``0..246``; column ``c`` has height
      ``z = -1.5 + 2 * k_c / 246`` m. Shared by both fields.
  """
  levels = np.zeros(GAP_NCOL, dtype=np.int64)
  for rising, (first, last), falling in _GAP_PLATFORMS:
    levels[first : last + 1] = GAP_MAX_LEVEL
    for col, k in {**rising, **falling}.items():
      levels[col] = k
  return levels


def stairs_column_levels() -> np.ndarray:
  """Integer levels ``L_c`` of one stair flight's columns (§9.2).

  Returns:
      ``[512]`` int array: ``L_c = c // 10`` for ``c <= 509`` and 0 for the
      last two columns; the flight height is ``z_f + s * L_c`` m with riser
      ``s`` = 0.4 (Stepper) or 0.8 (Stepper-Hard).
  """
  levels = np.arange(STAIRS_NCOL) // 10
  levels[510:] = 0
  return levels


@dataclass(frozen=True)
class TerrainXml:
  """MJCF fragments of one terrain.

  Attributes:
      assets: children of ``<asset>`` (``<hfield>`` elements); may be ``""``.
      geoms: ``<geom>`` elements to put directly in ``<worldbody>``.
      geom_names: names of the ground geoms, in declaration order.
  """

  assets: str
  geoms: str
  geom_names: tuple[str, ...]


def _fmt(*values: float) -> str:
  """Space-separated shortest round-trip text of ``values``."""
  return " ".join(repr(float(v)) for v in values)


def _hfield_asset(name: str, levels: np.ndarray, size: tuple[float, ...]) -> str:
  """``<hfield>`` with ``HFIELD_ROWS`` identical rows of ``levels`` ([ncol] int)."""
  data = " ".join(map(str, np.tile(levels, HFIELD_ROWS)))
  return f'<hfield name="{name}" nrow="{HFIELD_ROWS}" ncol="{levels.size}" size="{_fmt(*size)}" elevation="{data}"/>'


def _plane_geom(half_size: float, group: int, ground_attrs: str, z: float = 0.0) -> str:
  return (
    f'<geom name="floor" type="plane" pos="{_fmt(0, 0, z)}" size="{_fmt(half_size, half_size, 0.1)}" '
    f'group="{group}" {ground_attrs}/>'
  )


def _hfield_geom(name: str, hfield: str, x: float, z: float, group: int, ground_attrs: str) -> str:
  return f'<geom name="{name}" type="hfield" hfield="{hfield}" pos="{_fmt(x, 0, z)}" group="{group}" {ground_attrs}/>'


def terrain_xml(
  kind: str, *, ground_attrs: str, floor_half_size: float, floor_group: int = 0, floor_z: float = 0.0
) -> TerrainXml:
  """Build the ground of one terrain kind.

  Args:
      kind: one of ``TERRAINS``.
        ``"plane"``: plane at z = 0 (§7.1-7.2).
        ``"gap"``: two heightfields centred at x = 17 and 81 m, no plane (§9.1).
        ``"stairs"`` / ``"stairs_hard"``: plane at z = 0 plus 2 / 4 flights (§9.2).
      ground_attrs: extra XML attributes put verbatim on every ground geom
          (contype, conaffinity, condim, friction, margin, solref, solimp, ...).
      floor_half_size: plane half-size in x and y [m] (ray hits count inside it).
      floor_z: height of the ``"plane"`` floor [m] (Swimmer: -0.1).
      floor_group: geom group for the ``"plane"`` and ``"gap"`` grounds; the
          stairs terrain is always group 1, which the height ray uses (§9.2).

  Returns:
      The asset and worldbody fragments and the ground geom names.

  Raises:
      ValueError: if ``kind`` is not in ``TERRAINS``.
  """
  if kind == "plane":
    return TerrainXml("", _plane_geom(floor_half_size, floor_group, ground_attrs, floor_z), ("floor",))
  if kind == "gap":
    size = (GAP_HALF_SIZE, GAP_HALF_SIZE, GAP_ELEVATION, GAP_BASE_DEPTH)
    asset = _hfield_asset("terrain_gap", gap_column_levels(), size)
    names = tuple(f"gap_field_{i + 1}" for i in range(len(GAP_CENTRES_X)))
    geoms = "\n".join(
      _hfield_geom(n, "terrain_gap", x, GAP_BASE_Z, floor_group, ground_attrs)
      for n, x in zip(names, GAP_CENTRES_X, strict=False)
    )
    return TerrainXml(asset, geoms, names)
  if kind in _STAIRS:
    half_y, elevation, flights = _STAIRS[kind]
    size = (STAIRS_HALF_X, half_y, elevation, STAIRS_BASE_DEPTH)
    asset = _hfield_asset(f"terrain_{kind}", stairs_column_levels(), size)
    names = tuple(f"stair_flight_{i + 1}" for i in range(len(flights)))
    flight_geoms = [
      _hfield_geom(n, f"terrain_{kind}", x, z, 1, ground_attrs) for n, (x, z) in zip(names, flights, strict=False)
    ]
    geoms = "\n".join([_plane_geom(floor_half_size, 1, ground_attrs), *flight_geoms])
    return TerrainXml(asset, geoms, ("floor", *names))
  raise ValueError(f"unknown terrain kind {kind!r}; valid kinds: {', '.join(TERRAINS)}")
