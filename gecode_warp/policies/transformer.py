"""`LimbTransformer`: BodyGen's MoSAT stack with TopoPE [12.2], used by every policy and critic stage.

Tokens are the limbs of one robot (rows in creation order, padded to L). Attention is dense over a robot's valid limbs
(no tree mask); topology enters only through the learned path-index embedding, so apart from it the stack is
permutation-equivariant over rows. Padded rows never reach a valid row: they are masked out as keys, and their own
outputs are zeroed, so they also receive no gradient.

With a row `capacity`, the per-row layers (input projection, LayerNorms, QKV map, MLP) run on the valid rows only,
packed into [capacity, W]; only attention runs on the padded [B, L, L] layout. The valid rows' outputs are those of
the padded computation (padded rows reach no valid row either way), at a fraction of the work when robots have far
fewer limbs than L.

With `root_only` the stack returns the root row's features alone, and its last block computes only what they need:
keys and values of every row, but the query, the attention output and the MLP of the root row (the critic reads
nothing else).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

# cuDNN's fused attention is left out: on torch 2.11 (H100) it fails at run time ("mha_graph.execute ... is_good()")
# for bf16 batches as large as the critic's batch-wide root attention (53,000 robots; 70,000 fail alone too); the
# memory-efficient kernel takes the additive bias instead.
_SDPA_BACKENDS = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]


class _Block(nn.Module):
  """One pre-LN block: x + Attn(LN(x)), then x + MLP(LN(x)).

  Attention is single-head with bias-carrying Q, K, V maps (one fused Linear), scale 1/sqrt(width), no output
  projection and no dropout.
  """

  def __init__(self, width: int, mlp: int):
    super().__init__()
    self.attn_norm = nn.LayerNorm(width)
    self.qkv = nn.Linear(width, 3 * width)
    self.mlp_norm = nn.LayerNorm(width)
    self.mlp = nn.Sequential(nn.Linear(width, mlp), nn.SiLU(), nn.Linear(mlp, width))

  def forward(self, x: torch.Tensor, key_padding: torch.Tensor, packing: RowPacking | None = None) -> torch.Tensor:
    """x: [B, L, W], or [capacity, W] packed rows with `packing`; key_padding: [B, L] bool, True on padded rows.
    Returns x's shape."""
    qkv = self.qkv(self.attn_norm(x))
    q, k, v = (qkv if packing is None else packing.unpack(qkv)).chunk(3, dim=-1)
    attended = self._attend(q, k, v, key_padding)
    x = x + (attended if packing is None else packing.pack(attended))
    return x + self.mlp(self.mlp_norm(x))

  def forward_root(self, x: torch.Tensor, key_padding: torch.Tensor, packing: RowPacking | None = None) -> torch.Tensor:
    """The block's output at each robot's root row only, [B, W] (x and key_padding as in `forward`)."""
    width = x.shape[-1]
    kv = nn.functional.linear(self.attn_norm(x), self.qkv.weight[width:], self.qkv.bias[width:])
    k, v = (kv if packing is None else packing.unpack(kv)).chunk(2, dim=-1)
    root = x[:, 0] if packing is None else x[packing.root]  # [B, W]
    q = nn.functional.linear(self.attn_norm(root), self.qkv.weight[:width], self.qkv.bias[:width])
    root = root + self._attend(q[:, None], k, v, key_padding)[:, 0]
    return root + self.mlp(self.mlp_norm(root))

  def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_padding: torch.Tensor) -> torch.Tensor:
    """Single-head attention of queries q [B, Q, W] over keys and values [B, L, W]; returns [B, Q, W].

    One fused `scaled_dot_product_attention` call (forward and backward). Padded keys get the dtype's lowest finite
    score as an additive bias rather than -inf, so their weight is exactly 0 next to any valid key and a row with no
    valid key at all gets finite (uniform) weights instead of NaN.
    """
    bias = torch.zeros_like(key_padding, dtype=q.dtype).masked_fill(key_padding, torch.finfo(q.dtype).min)
    with sdpa_kernel(_SDPA_BACKENDS):
      out = nn.functional.scaled_dot_product_attention(q[:, None], k[:, None], v[:, None], bias[:, None, None, :])
    return out[:, 0]


class _Gather(torch.autograd.Function):
  """Rows `x[index]` ([M, C] -> [K, C]), zeroed where `keep` [K] bool is False (None: none zeroed), whose gradient
  gathers as well: `grad[back]` zeroed where `back_keep` is False, instead of autograd's scatter-add (atomics, and on
  the GPU contended where many padded rows read one zero row). Exact where `index` on its kept rows and `back` on its
  kept rows are inverse maps, and the rows of x that `back` drops get no gradient."""

  @staticmethod
  def forward(ctx, x, index, keep, back, back_keep):
    ctx.save_for_backward(back, back_keep)
    out = x.index_select(0, index)
    return out if keep is None else out.masked_fill(~keep[:, None], 0)

  @staticmethod
  def backward(ctx, grad):
    back, back_keep = ctx.saved_tensors
    return grad.index_select(0, back).masked_fill(~back_keep[:, None], 0), None, None, None, None


class RowPacking:
  """The valid rows of a [B, L] batch in row-major order, packed into `capacity` slots.

  `capacity` must be at least valid.sum() (the caller knows it without a host sync); surplus valid rows would be
  dropped. Unused slots hold a copy of row 0 (the first robot's root) and are never unpacked, so what they compute
  reaches no output and no gradient. `root` [B] int64 is the slot of each robot's row 0 (which must be valid).

  `pack` and `unpack` are each other's gradient on the used slots (both gathers, no scatter-add): `pack` passes no
  gradient from the unused slots back, which receive none where, as in `LimbTransformer`, only `unpack` and `root`
  read the packed rows out.

  Args:
    valid: [B, L] bool.
    capacity: number of packed slots.
  """

  def __init__(self, valid: torch.Tensor, capacity: int):
    self.shape = valid.shape
    flat = valid.flatten()
    rows = torch.arange(flat.numel(), device=valid.device)
    # [B * L] slot of each row; padded (and surplus) rows get slot `capacity`: none
    self.slot = torch.where(flat, torch.cumsum(flat, 0) - 1, capacity).clamp_max(capacity)
    read = torch.zeros(capacity + 1, dtype=torch.int64, device=valid.device)
    self.read = read.scatter(0, self.slot, rows)[:capacity]  # [capacity] source row of each slot (unused: row 0)
    self.root = self.slot.view(valid.shape)[:, 0]
    self._packed_row = self.slot < capacity  # [B * L]
    self._row_slot = self.slot.clamp_max(capacity - 1)  # [B * L], read where `_packed_row`
    self._used = torch.arange(capacity, device=valid.device) < flat.sum()  # [capacity]

  def pack(self, x: torch.Tensor) -> torch.Tensor:
    """[B, L, C] -> [capacity, C]."""
    return _Gather.apply(x.reshape(-1, x.shape[-1]), self.read, None, self._row_slot, self._packed_row)

  def unpack(self, packed: torch.Tensor) -> torch.Tensor:
    """[capacity, C] -> [B, L, C], zeros on the rows not packed."""
    rows = _Gather.apply(packed, self._row_slot, self._packed_row, self.read, self._used)
    return rows.view(*self.shape, packed.shape[-1])


def _same(x: torch.Tensor) -> torch.Tensor:
  return x


class LimbTransformer(nn.Module):
  """Input projection + path-index embedding, then `depth` pre-LN blocks; no final LN.

  Args:
    d_in: width of the per-limb input rows.
    width: token width W.
    depth: number of blocks.
    mlp: hidden width of each block's MLP.
    num_index: rows of the path-index embedding table (path indices must be < this) [4.5].
    cond_dim: width of an optional per-limb condition (GeCode's AdaConcat output, 0: none). It is
      concatenated to each token after the input projection and the (W + cond_dim)-wide token is
      re-projected to W before the blocks [13.7]. It is computed for the rows the layers run on only.
  """

  def __init__(
    self, d_in: int, width: int = 64, depth: int = 3, mlp: int = 256, num_index: int = 256, cond_dim: int = 0
  ):
    super().__init__()
    if depth < 1:
      raise ValueError(f"depth must be >= 1, got {depth}")
    self.width = width
    self.cond_dim = cond_dim
    self.input = nn.Linear(d_in, width)
    self.index_embedding = nn.Embedding(num_index, width)
    self.reproject = nn.Linear(width + cond_dim, width) if cond_dim else None
    self.blocks = nn.ModuleList(_Block(width, mlp) for _ in range(depth))

  def forward(
    self,
    x: torch.Tensor,
    index: torch.Tensor,
    valid: torch.Tensor,
    cond: Callable[[torch.Tensor | None], torch.Tensor] | None = None,
    capacity: int | None = None,
    root_only: bool = False,
  ) -> torch.Tensor:
    """Per-limb features, or the root row's alone.

    Args:
      x: [B, L, d_in] float rows.
      index: [B, L] int64 path index, in [0, num_index).
      valid: [B, L] bool, the row holds a limb.
      cond: the per-row condition, given exactly when cond_dim > 0: cond(None) -> [B, L, cond_dim] float, and
        cond(rows) -> [R, cond_dim] for `rows` [R] int64 flat indices into the B x L rows (e.g. a `functools.partial`
        of `AdaConcat`).
      capacity: run the per-row layers on the valid rows only, packed into this many slots (at least valid.sum(),
        see `RowPacking`); None runs them on all B * L rows.
      root_only: return the root row's features only (row 0, which must be valid).

    Returns:
      [B, L, W] features, 0 on padded rows; [B, W] with `root_only`.
    """
    if (cond is None) != (self.cond_dim == 0):
      raise ValueError(f"cond must be given exactly when cond_dim > 0 (cond_dim={self.cond_dim})")
    padding = ~valid
    packing = None if capacity is None else RowPacking(valid, capacity)
    rows = _same if packing is None else packing.pack
    h = self.input(rows(x)) + self.index_embedding(rows(index[..., None]).squeeze(-1))
    if cond is not None:
      h = self.reproject(torch.cat([h, cond(None if packing is None else packing.read)], dim=-1))
    for block in self.blocks[:-1] if root_only else self.blocks:
      h = block(h, padding, packing)
    if root_only:
      return self.blocks[-1].forward_root(h, padding, packing)
    return h.masked_fill(padding[..., None], 0.0) if packing is None else packing.unpack(h)
