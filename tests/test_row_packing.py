"""Row-saving paths change no numbers: the transformer on valid rows only against the padded one, its root-only
output against the root row of the full one, and a PPO update with `pack_rows` against one without."""

import functools

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from gecode_warp.morphogene.genes import AdaConcat
from gecode_warp.policies import LimbTransformer
from gecode_warp.policies.transformer import RowPacking


def test_row_packing_round_trip():
  valid = torch.tensor([[True, True, False], [True, False, False]])
  packing = RowPacking(valid, 5)
  assert packing.read.tolist() == [0, 1, 3, 0, 0]  # unused slots read row 0
  assert packing.slot.tolist() == [0, 1, 5, 2, 5, 5]  # padded rows unpack from slot `capacity`, a zero row
  x = torch.arange(6.0).view(2, 3, 1) + 1
  packed = packing.pack(x)
  assert packed.squeeze(-1).tolist() == [1.0, 2.0, 4.0, 1.0, 1.0]  # unused slots: copies of row 0
  assert packing.unpack(packed).squeeze(-1).tolist() == [[1.0, 2.0, 0.0], [4.0, 0.0, 0.0]]


def limb_batch(g: torch.Generator, b: int = 8, n: int = 9, d: int = 11):
  """Random float64 rows [b, n, d], path indices [b, n] and validity [b, n] (1..n valid rows per robot)."""
  valid = torch.arange(n) < torch.randint(1, n + 1, (b,), generator=g)[:, None]
  x = torch.randn(b, n, d, generator=g, dtype=torch.float64)
  index = torch.randint(0, 256, (b, n), generator=g)
  return x, index, valid


def test_packed_transformer_matches_padded_forward_and_gradients():
  """With and without an AdaConcat condition, which the packed stack computes for its packed rows alone."""
  g = torch.Generator().manual_seed(0)
  x, index, valid = limb_batch(g)
  gene = torch.randn(valid.shape[0], 4, generator=g, dtype=torch.float64)
  for cond_dim in (0, 4):
    torch.manual_seed(1)
    net = LimbTransformer(11, cond_dim=cond_dim).double()
    ada = AdaConcat(gene_dim=4).double()
    c = functools.partial(ada, gene, index) if cond_dim else None
    params = [*net.parameters(), *ada.parameters()] if cond_dim else list(net.parameters())
    for capacity in (int(valid.sum()), int(valid.sum()) + 5):
      padded, packed = net(x, index, valid, c), net(x, index, valid, c, capacity)
      torch.testing.assert_close(packed, padded, rtol=0, atol=1e-12)
      weights = torch.randn(padded.shape, generator=g, dtype=torch.float64)
      grads = [torch.autograd.grad((out * weights).sum(), params) for out in (padded, packed)]
      for a, p in zip(*grads, strict=True):
        torch.testing.assert_close(p, a, rtol=0, atol=1e-10)


class _OpNames(TorchDispatchMode):
  """Records the names of the aten operators run under it."""

  def __init__(self):
    super().__init__()
    self.names = set()

  def __torch_dispatch__(self, func, types, args=(), kwargs=None):
    self.names.add(func.overloadpacket.__name__)
    return func(*args, **(kwargs or {}))


def test_packing_passes_gradients_back_by_gathers():
  """The packed stack's backward has no scatter-add: autograd's gradient of a gather (index_add) would pile the
  gradients of all padded rows onto the one zero row `unpack` reads them from, atomics contended on a GPU. The input
  rows' gradients are the padded stack's."""
  g = torch.Generator().manual_seed(4)
  x, index, valid = limb_batch(g)
  torch.manual_seed(5)
  net = LimbTransformer(11).double()
  weights = torch.randn(*valid.shape, 64, generator=g, dtype=torch.float64)
  grads = []
  for capacity in (None, int(valid.sum()) + 2):
    rows = x.clone().requires_grad_()
    loss = (net(rows, index, valid, capacity=capacity) * weights).sum()
    with _OpNames() as ops:
      loss.backward()
    grads.append(rows.grad)
  assert "index_select" in ops.names and not ops.names & {"index_add", "index_put", "scatter_add"}, ops.names
  torch.testing.assert_close(grads[1], grads[0], rtol=0, atol=1e-12)


def test_packed_transformer_asks_its_condition_for_the_packed_rows_only():
  """With a capacity the condition is called once, with `RowPacking.read` (capacity flat row indices, unused slots
  reading row 0), never for all B x L rows; without one, once with None (all rows)."""
  g = torch.Generator().manual_seed(0)
  x, index, valid = limb_batch(g)
  gene = torch.randn(valid.shape[0], 4, generator=g, dtype=torch.float64)
  ada = AdaConcat(gene_dim=4).double()
  asked = []

  def cond(rows):
    asked.append(rows)
    return ada(gene, index, rows)

  net = LimbTransformer(11, cond_dim=4).double()
  capacity = int(valid.sum()) + 5
  net(x, index, valid, cond, capacity)
  assert len(asked) == 1 and asked[0] is not None and asked[0].shape == (capacity,)
  assert torch.equal(asked[0], RowPacking(valid, capacity).read)
  assert torch.equal(asked[0][-5:], torch.zeros(5, dtype=torch.int64))
  net(x, index, valid, cond)
  assert len(asked) == 2 and asked[1] is None


def test_root_only_output_matches_the_full_root_row():
  g = torch.Generator().manual_seed(2)
  x, index, valid = limb_batch(g)
  b = valid.shape[0]
  torch.manual_seed(3)
  net = LimbTransformer(11).double()
  weights = torch.randn(b, 64, generator=g, dtype=torch.float64)
  full = net(x, index, valid)[:, 0]
  full_grads = torch.autograd.grad((full * weights).sum(), list(net.parameters()))
  for capacity in (None, int(valid.sum()) + 3):
    root = net(x, index, valid, capacity=capacity, root_only=True)
    assert root.shape == (b, 64)
    torch.testing.assert_close(root, full, rtol=0, atol=1e-12)
    grads = torch.autograd.grad((root * weights).sum(), list(net.parameters()))
    for a, r in zip(full_grads, grads, strict=True):
      torch.testing.assert_close(r, a, rtol=0, atol=1e-10)


@pytest.mark.parametrize("algo", ["bodygen", "gecode"])
def test_packed_update_matches_padded(twin_learners, twin_update, assert_same_networks, algo):
  """Two updates of crawler (design and control minibatches, some mixed) with and without `pack_rows`."""
  env, padded, packed = twin_learners(algo, pack_rows=True)
  for epoch in range(2):
    batch, expected, result = twin_update(padded, packed, seed=epoch)
    for key, value in expected.items():
      torch.testing.assert_close(result[key], value, rtol=1e-4, atol=1e-5, msg=key)
    assert_same_networks(padded, packed, rtol=1e-4, atol=1e-5)  # float32 sums in another order, then Adam
  rows = batch.valid_rows.sum(1)
  assert padded._capacity is None and packed._capacity % packed.cfg.minibatch == 0
  assert (
    packed.cfg.minibatch <= packed._capacity < packed.cfg.minibatch * env.num_limbs and int(rows.max()) < env.num_limbs
  )
