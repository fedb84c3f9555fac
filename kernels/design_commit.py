"""Kernels that move committed designs between the main model and the staging model.

A commit runs as a device-side loop (`wp.capture_while`): `select_pending` takes up to K worlds
marked pending, `gather_rows` copies their design rows into the K staging worlds,
`mujoco_warp.set_const` runs on the staging model, and `scatter_rows` copies the derived rows
back. Every launch has a fixed size (K rows or one thread); only the number of iterations
depends on the data (`select_pending` writes the remaining count, the loop's condition).
"""

from __future__ import annotations

import warp as wp


@wp.kernel
def select_pending(
  capacity: int,
  # In/out:
  pending: wp.array[int],
  # Out:
  rows_out: wp.array[int],
  valid_out: wp.array[int],
  remaining_out: wp.array[int],
):
  """One thread: move up to `capacity` pending worlds (pending[w] != 0) into rows_out / valid_out."""
  taken = int(0)
  left = int(0)
  for world in range(pending.shape[0]):
    if pending[world] != 0:
      if taken < capacity:
        rows_out[taken] = world
        valid_out[taken] = 1
        pending[world] = 0
        taken += 1
      else:
        left += 1
  for j in range(taken, capacity):
    rows_out[j] = 0
    valid_out[j] = 0
  remaining_out[0] = left


@wp.kernel
def gather_rows(
  src: wp.array2d[float],
  rows: wp.array[int],
  valid: wp.array[int],
  # Out:
  dst_out: wp.array2d[float],
):
  """dst_out[j, :] = src[rows[j], :] for valid j; launch dim (K, F)."""
  j, col = wp.tid()
  if valid[j] != 0:
    dst_out[j, col] = src[rows[j], col]


@wp.kernel
def scatter_rows(
  src: wp.array2d[float],
  rows: wp.array[int],
  valid: wp.array[int],
  cols: wp.array[int],
  # Out:
  dst_out: wp.array2d[float],
):
  """dst_out[rows[j], cols[c]] = src[j, cols[c]] for valid j; launch dim (K, C)."""
  j, c = wp.tid()
  if valid[j] != 0:
    col = cols[c]
    dst_out[rows[j], col] = src[j, col]
