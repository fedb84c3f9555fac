"""The masked M^-1 kernels of the design commit against torch's float64 inverse."""

import numpy as np
import torch
import warp as wp
from gecode_warp.kernels import design_constants as k


def _tree_mass_matrix(rng: np.random.Generator, n: int, parent: np.ndarray) -> np.ndarray:
  """[n, nv, nv] symmetric positive definite matrices whose non-zeros are the (dof, ancestor) pairs of `parent`."""
  nv = len(parent)
  lower = np.zeros((n, nv, nv))
  for i in range(nv):
    lower[:, i, i] = 1.0
    j = parent[i]
    while j >= 0:
      lower[:, i, j] = rng.normal(size=n)
      j = parent[j]
  diag = rng.uniform(0.5, 2.0, size=(n, nv))
  return lower.transpose(0, 2, 1) @ (diag[:, :, None] * lower)  # L^T D L has no fill-in outside the ancestors


def test_mass_matrix_inverse_matches_torch_and_skips_masked_worlds():
  rng = np.random.default_rng(0)
  parent = np.array([-1, 0, 1, 2, 3, 4, 5, 5, 7, 5, 9, -1, 11, 12])  # a free root, two branches, a second tree
  n, nv = 5, len(parent)
  mass = _tree_mass_matrix(rng, n, parent)
  rows, cols = np.tril_indices(nv)
  keep = mass[0][rows, cols] != 0.0
  rows, cols = rows[keep], cols[keep]
  assert keep.sum() < len(keep)  # sibling branches and the two trees are structural zeros, left out of the CSR pattern
  values = mass[:, rows, cols].astype(np.float32)
  mask = np.array([1, 0, 1, 1, 0], dtype=np.int32)
  ints = lambda x: wp.array(np.asarray(x, dtype=np.int32), dtype=int, device="cpu")  # noqa: E731
  factor = wp.full((nv, nv, n), 7.0, dtype=wp.float64, device="cpu")  # stale scratch must not leak in
  column = wp.full((n, nv, nv), 7.0, dtype=wp.float64, device="cpu")
  out = wp.full((n, nv, nv), -1.0, dtype=float, device="cpu")
  wp.launch(
    k.mass_matrix_factor,
    dim=n,
    inputs=[ints(mask), ints(parent), ints(rows), ints(cols), wp.array(values, dtype=float, device="cpu")],
    outputs=[factor],
    device="cpu",
  )
  wp.launch(
    k.mass_matrix_inverse, dim=(n, nv), inputs=[ints(mask), ints(parent), factor, column], outputs=[out], device="cpu"
  )
  got = torch.as_tensor(out.numpy())
  dense = np.zeros((n, nv, nv))
  dense[:, rows, cols] = values
  dense[:, cols, rows] = values
  want = torch.linalg.inv(torch.as_tensor(dense)).float()
  on = torch.as_tensor(mask.astype(bool))
  torch.testing.assert_close(got[on], want[on], rtol=1e-5, atol=1e-6)
  assert (got[~on] == -1.0).all()
  assert (factor.numpy()[..., ~mask.astype(bool)] == 7.0).all()
