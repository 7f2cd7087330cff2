"""point_to_node_partition: numpy oracle, parity torch vs Warp, both variants, edge cases, bad input."""
import numpy as np
import pytest
import torch

from miretr_fast import ops


def _oracle(points, nodes, k, pl, nl, authors):
    """Independent float64 numpy version (per cloud, lexsort for ties)."""
    n, m = len(points), len(nodes)
    p2n = np.full(n, m)
    idx = np.full((m, k), n)
    po, no = np.concatenate([[0], np.cumsum(pl)]), np.concatenate([[0], np.cumsum(nl)])
    for b in range(len(pl)):
        P, N = points[po[b]:po[b + 1]], nodes[no[b]:no[b + 1]]
        if len(P) == 0 or len(N) == 0:
            continue
        d = ((N[:, None, :] - P[None, :, :]) ** 2).sum(-1)
        own = d.argmin(0)  # first minimum = smaller node index
        p2n[po[b]:po[b + 1]] = own + no[b]
        for j in range(len(N)):
            cols = np.arange(len(P))
            order = np.lexsort((cols, d[j]))
            if authors:
                sel = order[:k]
                row = np.where(own[sel] == j, sel + po[b], n)
                idx[no[b] + j, : len(row)] = row
            else:
                sel = [c for c in order if own[c] == j][:k]
                idx[no[b] + j, : len(sel)] = np.array(sel, dtype=np.int64) + po[b]
    masks = np.zeros(m, bool)
    masks[p2n[p2n < m]] = True
    return p2n, masks, idx, idx < n


@pytest.mark.parametrize("authors", [False, True])
def test_partition_matches_oracle_and_backends(authors):
    g = torch.Generator().manual_seed(1)
    points = torch.rand(900, 3, generator=g, dtype=torch.float64).float()
    pl = torch.tensor([600, 0, 300])
    nodes, nl = ops.grid_subsample(points, pl, 0.25, backend="torch")
    want = _oracle(points.double().numpy(), nodes.double().numpy(), 16, pl.numpy(), nl.numpy(), authors)
    for backend in ("torch", "warp"):
        got = ops.point_to_node_partition(points, nodes, 16, pl, nl, authors_variant=authors, backend=backend)
        for g_, w in zip(got, want):
            assert np.array_equal(g_.numpy(), w), backend
    if not authors:  # corrected: a node owning >= k points lists exactly k
        owned = torch.bincount(got[0], minlength=nodes.shape[0] + 1)[:-1]
        assert torch.equal(got[3].sum(1), owned.clamp(max=16))


def test_corrected_and_authors_variant_differ_and_nodes_without_points():
    points = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.9, 0, 0], [1.0, 0, 0]])
    nodes = torch.tensor([[0.05, 0, 0], [0.96, 0, 0], [5.0, 0, 0]])  # node 2 owns nothing
    for backend in ("torch", "warp"):
        p2n, nm, idx, msk = ops.point_to_node_partition(points, nodes, 2, backend=backend)
        assert p2n.tolist() == [0, 0, 0, 1, 1] and nm.tolist() == [True, True, False]
        assert idx.tolist() == [[0, 1], [4, 3], [5, 5]] and msk[2].tolist() == [False, False]
        # authors: node 1's 3 nearest overall are 3, 4, 2 -> 2 belongs to node 0 and is masked in place
        _, _, ia, ma = ops.point_to_node_partition(points, nodes, 3, authors_variant=True, backend=backend)
        assert ia[1].tolist() == [4, 3, 5] and ma[1].tolist() == [True, True, False]


def test_bad_input():
    p = torch.rand(10, 3)
    with pytest.raises(ValueError, match="nodes"):
        ops.point_to_node_partition(p, p[:, :2])
    with pytest.raises(ValueError, match="k must be"):
        ops.point_to_node_partition(p, p, 0)
    with pytest.raises(ValueError, match="node_lengths"):
        ops.point_to_node_partition(p, p, 4, point_lengths=[10])
    with pytest.raises(TypeError, match="authors_variant"):
        ops.point_to_node_partition(p, p, 4, authors_variant=1)


@pytest.mark.cuda
@pytest.mark.parametrize("authors", [False, True])
def test_cuda_parity(authors):
    g = torch.Generator().manual_seed(2)
    points = torch.rand(30000, 3, generator=g)
    pl = torch.tensor([20000, 10000])
    nodes, nl = ops.grid_subsample(points, pl, 0.08, backend="torch")
    want = ops.point_to_node_partition(points, nodes, 64, pl, nl, authors_variant=authors, backend="torch")
    got = ops.point_to_node_partition(points.cuda(), nodes.cuda(), 64, pl.cuda(), nl.cuda(),
                                      authors_variant=authors, backend="warp")
    for a, b in zip(got, want):
        assert torch.equal(a.cpu(), b)
