"""Terrain MJCF checks by ray casts against the compiled MuJoCo model (spec §9.1, §9.2, §15.3)."""

import mujoco
import numpy as np
import pytest
from gecode_warp.scenes import terrain

ATTRS = 'contype="1" conaffinity="1" condim="3" friction="1 0.5 0.5" margin="0.005"'

# §9.1 table, transcribed independently: plateau column ranges, edge {col: k},
# and the field-1 half-height x-intervals.
PLATEAUS = [
  (7, 23),
  (32, 47),
  (57, 72),
  (82, 97),
  (107, 122),
  (132, 147),
  (157, 172),
  (181, 197),
  (206, 222),
  (231, 246),
  (256, 271),
  (281, 296),
  (306, 321),
  (331, 346),
  (356, 371),
  (380, 396),
  (405, 420),
  (430, 445),
  (455, 470),
  (480, 495),
]
EDGES = {
  6: 28,
  24: 46,
  31: 55,
  48: 245,
  49: 17,
  56: 98,
  73: 229,
  81: 139,
  98: 203,
  106: 176,
  123: 170,
  131: 207,
  148: 132,
  156: 232,
  173: 90,
  180: 22,
  198: 50,
  205: 50,
  223: 22,
  230: 85,
  247: 233,
  255: 128,
  272: 210,
  280: 168,
  297: 180,
  305: 201,
  322: 139,
  330: 227,
  347: 98,
  354: 13,
  355: 244,
  372: 58,
  379: 43,
  397: 31,
  404: 74,
  421: 238,
  429: 118,
  446: 215,
  454: 158,
  471: 186,
  479: 192,
}
INTERVALS_1 = [
  (-14.168, -11.947),
  (-10.946, -8.725),
  (-7.738, -5.502),
  (-4.542, -2.278),
  (-1.334, 0.939),
  (1.885, 4.144),
  (5.109, 7.340),
  (8.331, 10.552),
  (11.553, 13.774),
  (14.768, 16.996),
  (17.965, 20.221),
  (21.167, 23.441),
  (24.384, 26.647),
  (27.607, 29.843),
  (30.831, 33.052),
  (34.053, 36.274),
  (37.271, 39.495),
  (40.472, 42.720),
  (43.670, 45.941),
  (46.885, 49.000),
]


def build(kind, floor_half_size=30.0, floor_group=0):
  t = terrain.terrain_xml(kind, ground_attrs=ATTRS, floor_half_size=floor_half_size, floor_group=floor_group)
  xml = (
    f"<mujoco><asset>{t.assets}</asset><worldbody>{t.geoms}"
    '<body name="dummy" pos="0 0 200"><geom type="sphere" size="0.1" group="2"/></body>'
    "</worldbody></mujoco>"
  )
  m = mujoco.MjModel.from_xml_string(xml)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  return t, m, d


def ray_z(m, d, x, y=0.0, top=500.0):
  """Hit height of a ray cast straight down from (x, y, top) on groups 0 and 1, or None."""
  geomgroup = np.array([1, 1, 0, 0, 0, 0], dtype=np.uint8)
  geomid = np.zeros(1, dtype=np.int32)
  dist = mujoco.mj_ray(m, d, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]), geomgroup, 1, -1, geomid)
  return None if geomid[0] < 0 else top - dist


def crossing(m, d, lo, hi, level=-0.5):
  """Bisect the x in [lo, hi] where the surface crosses `level` (z(lo) and z(hi) on opposite sides)."""
  above_lo = ray_z(m, d, lo) > level
  for _ in range(40):
    mid = 0.5 * (lo + hi)
    if (ray_z(m, d, mid) > level) == above_lo:
      lo = mid
    else:
      hi = mid
  return 0.5 * (lo + hi)


@pytest.fixture(scope="module")
def gap():
  return build("gap")


@pytest.fixture(scope="module")
def stairs():
  return build("stairs")


@pytest.fixture(scope="module")
def stairs_hard():
  return build("stairs_hard")


def test_gap_column_levels_match_table():
  k = terrain.gap_column_levels()
  assert k.shape == (496,) and k.dtype.kind == "i"
  plateau = np.zeros(496, bool)
  for a, b in PLATEAUS:
    plateau[a : b + 1] = True
  np.testing.assert_array_equal(np.flatnonzero(k == 246), np.flatnonzero(plateau))
  edge_cols = np.flatnonzero((k > 0) & (k < 246))
  assert edge_cols.tolist() == sorted(EDGES)
  assert [int(k[c]) for c in sorted(EDGES)] == [EDGES[c] for c in sorted(EDGES)]
  assert k.min() == 0 and k.max() == 246


def test_gap_levels_give_table_intervals():
  """Half-height crossings of the piecewise-linear column profile match all 20 intervals."""
  x = -15.0 + np.arange(496) * 64.0 / 495.0
  above = terrain.gap_column_levels() > 123  # h = 0.5 <=> k = 123; no column equals 123
  z = -1.5 + 2.0 * terrain.gap_column_levels() / 246.0
  ups = np.flatnonzero(~above[:-1] & above[1:])
  downs = np.flatnonzero(above[:-1] & ~above[1:])

  def cross(c):
    return x[c] + (-0.5 - z[c]) / (z[c + 1] - z[c]) * (x[c + 1] - x[c])

  starts, ends = [cross(c) for c in ups], [cross(c) for c in downs] + [49.0]
  np.testing.assert_allclose(np.c_[starts, ends], INTERVALS_1, atol=1e-3)


def test_gap_spot_heights(gap):
  t, m, d = gap
  assert t.geom_names == ("gap_field_1", "gap_field_2")
  assert m.ngeom == 3 and (m.geom_type[:2] == mujoco.mjtGeom.mjGEOM_HFIELD).all()
  for x, z in [(0.0, 0.5), (1.4, -1.5), (49.4, -1.5), (49.9, 0.431), (112.9, 0.5)]:
    assert ray_z(m, d, x) == pytest.approx(z, abs=2e-3), x
    assert ray_z(m, d, x, y=25.0) == pytest.approx(z, abs=2e-3), x  # rows identical
  assert ray_z(m, d, 113.5) is None
  assert ray_z(m, d, -15.5) is None


@pytest.mark.parametrize("platform, field", [(1, 1), (5, 1), (20, 1), (1, 2)])
def test_gap_platform_edges(gap, platform, field):
  _, m, d = gap
  lo, hi = INTERVALS_1[platform - 1]
  shift = 64.0 * (field - 1)
  assert crossing(m, d, lo + shift - 0.05, lo + shift + 0.05) == pytest.approx(lo + shift, abs=2e-3)
  assert crossing(m, d, hi + shift - 0.05, hi + shift + 0.05) == pytest.approx(hi + shift, abs=2e-3)


def test_stairs_column_levels():
  L = terrain.stairs_column_levels()
  assert L.shape == (512,) and L.dtype.kind == "i"
  assert L[0] == 0 and L[9] == 0 and L[10] == 1 and L[509] == 50
  assert L[510] == 0 and L[511] == 0
  assert (np.diff(L[:510]) >= 0).all() and L.max() == 50


def test_stairs_spot_heights(stairs):
  t, m, d = stairs
  assert t.geom_names == ("floor", "stair_flight_1", "stair_flight_2")
  assert (m.geom_group[:3] == 1).all()
  for x, z in [(2.2, 0.0), (2.5, 0.395), (4.5, 0.795), (6.5, 1.195), (101.0, 20.0), (150.0, 29.6), (201.0, 40.0)]:
    assert ray_z(m, d, x) == pytest.approx(z, abs=1e-3), x
  assert ray_z(m, d, 2.5, y=29.0) == pytest.approx(0.395, abs=1e-3)
  assert ray_z(m, d, 2.5, y=31.0) is None  # beyond the y half-width and the plane


def test_stairs_column_positions(stairs):
  """Column c of flight 1 sits at x = 51.5 - 51 + c * 102/511 (riser 1 spans columns 9-10)."""
  _, m, d = stairs
  dx = 102.0 / 511.0
  x9, x10 = 0.5 + 9 * dx, 0.5 + 10 * dx
  assert ray_z(m, d, x9 - 1e-3) == pytest.approx(0.0, abs=1e-5)  # plane, flight level 0 below it
  assert ray_z(m, d, 0.5 * (x9 + x10)) == pytest.approx(-0.005 + 0.2, abs=1e-4)
  assert ray_z(m, d, x10 + 1e-3) == pytest.approx(0.395, abs=1e-5)


def test_stairs_hard(stairs_hard):
  t, m, d = stairs_hard
  assert t.geom_names == ("floor", *(f"stair_flight_{i}" for i in range(1, 5)))
  assert (m.geom_group[:5] == 1).all()
  assert ray_z(m, d, 2.5) == pytest.approx(0.795, abs=1e-3)
  assert ray_z(m, d, 4.5) - ray_z(m, d, 2.5) == pytest.approx(0.8, abs=1e-4)
  assert ray_z(m, d, 400.0) == pytest.approx(160.01, abs=1e-3)
  assert ray_z(m, d, 95.0, y=99.0) == pytest.approx(-0.005 + 0.8 * 47, abs=1e-3)


def test_plane_and_attrs():
  t, m, d = build("plane", floor_half_size=200.0, floor_group=0)
  assert t.assets == "" and t.geom_names == ("floor",)
  g = m.geom("floor")
  assert g.type[0] == mujoco.mjtGeom.mjGEOM_PLANE and g.group[0] == 0
  np.testing.assert_allclose(g.size, [200.0, 200.0, 0.1])
  np.testing.assert_allclose(g.friction, [1.0, 0.5, 0.5])
  assert g.margin[0] == pytest.approx(0.005)
  assert g.contype[0] == 1 and g.conaffinity[0] == 1 and g.condim[0] == 3
  assert ray_z(m, d, 150.0) == pytest.approx(0.0)
  assert ray_z(m, d, 250.0) is None


def test_names_match_model():
  for kind in terrain.TERRAINS:
    t, m, _ = build(kind)
    assert tuple(m.geom(i).name for i in range(len(t.geom_names))) == t.geom_names


def test_unknown_kind():
  with pytest.raises(ValueError, match="plane, gap, stairs, stairs_hard"):
    terrain.terrain_xml("moon", ground_attrs="", floor_half_size=1.0)
