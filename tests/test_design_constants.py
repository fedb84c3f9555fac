"""The masked M^-1 kernel of the design commit against torch's float64 inverse."""

import numpy as np
import torch
import warp as wp
from gecode_warp.kernels import design_constants as k


def test_mass_matrix_inverse_matches_torch_and_skips_masked_worlds():
  rng = np.random.default_rng(0)
  n, nv = 5, 9
  a = rng.normal(size=(n, nv, nv))
  mass = a @ a.transpose(0, 2, 1) + nv * np.eye(nv)  # symmetric positive definite
  mass[:, 0, 5:] = mass[:, 5:, 0] = 0.0  # structural zeros are left out of the CSR pattern
  rows, cols = np.tril_indices(nv)
  keep = mass[0][rows, cols] != 0.0
  rows, cols = rows[keep], cols[keep]
  values = mass[:, rows, cols].astype(np.float32)
  mask = np.array([1, 0, 1, 1, 0], dtype=np.int32)
  ints = lambda x: wp.array(x.astype(np.int32), dtype=int, device="cpu")  # noqa: E731
  work = wp.full((nv, nv, n), 7.0, dtype=wp.float64, device="cpu")  # stale scratch must not leak in
  out = wp.full((n, nv, nv), -1.0, dtype=float, device="cpu")
  wp.launch(
    k.mass_matrix_inverse,
    dim=n,
    inputs=[ints(mask), ints(rows), ints(cols), wp.array(values, dtype=float, device="cpu"), work],
    outputs=[out],
    device="cpu",
  )
  got = torch.as_tensor(out.numpy())
  dense = np.zeros((n, nv, nv))
  dense[:, rows, cols] = values
  dense[:, cols, rows] = values
  want = torch.linalg.inv(torch.as_tensor(dense)).float()
  on = torch.as_tensor(mask.astype(bool))
  torch.testing.assert_close(got[on], want[on], rtol=1e-5, atol=1e-7)
  assert (got[~on] == -1.0).all()
