"""Datasets, collate (pyramid + loss ground truth), checked against brute-force numpy."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from miretr_fast.data.collate import Collate, HostCollate, collate, move_batch
from miretr_fast.data.config import DataConfig
from miretr_fast.data.dataset import NpzSceneDataset, SyntheticSceneDataset, scene_to_item
from miretr_fast.data.scene_complete import make_complete_scene

CFG = replace(DataConfig(), diameter_range=(0.03, 0.04))


@pytest.fixture(scope="module")
def item():
    return scene_to_item(make_complete_scene("train", 1, CFG, num_instances=3, family="washer"))


@pytest.fixture(scope="module")
def batch(item):
    return collate([item], CFG, backend="torch")


def _apply(p, x):
    return x @ p[:3, :3].T + p[:3, 3]


def test_pyramid_layout(batch, item):
    pyr = batch["pyramid"]
    assert len(pyr.points) == CFG.num_stages
    assert pyr.lengths[0].tolist() == [len(item["points"]), len(item["model_points"])]
    assert batch["features"].shape == (pyr.points[0].shape[0], 1)
    assert all(int(l.min()) > 0 for l in pyr.lengths)
    assert batch["stage_lengths"] == [l.tolist() for l in pyr.lengths]
    assert all(type(v) is int for row in batch["stage_lengths"] for v in row)


def test_model_takes_the_host_stage_lengths(batch):
    """MIRETR splits the clouds by the collate's host-side ``stage_lengths`` (no device read) with the same
    result as by the device lengths, and refuses sizes that do not split the stages' points."""
    from miretr_fast.model import MIRETR, get_config

    torch.manual_seed(0)
    model = MIRETR(get_config("tiny")).eval()
    plain = {k: v for k, v in batch.items() if k != "stage_lengths"}
    with torch.no_grad():
        a = model(batch, generator=torch.Generator().manual_seed(1))
        b = model(plain, generator=torch.Generator().manual_seed(1))
    for key in ("ref_node_feats", "src_node_feats", "ref_feats", "src_feats"):
        assert torch.equal(a[key], b[key]), key
    bad = dict(batch, stage_lengths=[list(r) for r in batch["stage_lengths"]])
    bad["stage_lengths"][3][0] += 1
    with pytest.raises(ValueError, match="does not split"):
        model(bad)
    with pytest.raises(ValueError, match="2 clouds"):
        model(dict(batch, stage_lengths=[r + [1] for r in batch["stage_lengths"]]))


def test_node_labels_and_masks_match_brute_force(batch, item):
    pyr, g = batch["pyramid"], batch["gt"][0]
    nr, nm = pyr.lengths[-1].tolist()
    ref_c, src_c = pyr.points[-1][:nr].double().numpy(), pyr.points[-1][nr:].double().numpy()
    poses = item["poses"].double().numpy()
    moved = np.stack([_apply(p, src_c) for p in poses])  # (K, M, 3)
    d = np.linalg.norm(ref_c[:, None, None] - moved[None], axis=-1).reshape(nr, -1)
    expect = np.where(d.min(1) < CFG.superpoint_voxel, d.argmin(1) // nm, -1)
    np.testing.assert_array_equal(g["node_labels"].numpy(), expect)
    assert (expect >= 0).mean() > 0.9  # a complete scene has almost no background superpoint
    knn, mask = g["node_knn"].numpy(), g["node_knn_mask"].numpy()
    lab = np.append(expect, -2)
    np.testing.assert_array_equal(mask, (lab[knn] == expect[:, None]) & (knn < nr))
    assert (knn[:, 0] == np.arange(nr)).all()  # self first


def test_node_correspondences(batch, item):
    pyr, g = batch["pyramid"], batch["gt"][0]
    nr, _ = pyr.lengths[-1].tolist()
    ref_c, src_c = pyr.points[-1][:nr].numpy(), pyr.points[-1][nr:].numpy()
    corr, ov, inst = g["node_corr"].numpy(), g["node_corr_overlap"].numpy(), g["node_corr_instance"].numpy()
    assert len(corr) > 0 and ((ov > 0.05) & (ov <= 1)).all()
    assert set(inst.tolist()) == {0, 1, 2}
    poses = item["poses"].numpy()
    d = np.array([np.linalg.norm(ref_c[i] - _apply(poses[k], src_c[j])) for (i, j), k in zip(corr, inst)])
    assert (d[ov > 0.5] < CFG.superpoint_voxel).all()  # strongly overlapping patches sit at matching nodes
    lab = g["node_labels"].numpy()
    assert (lab[corr[ov > 0.3, 0]] == inst[ov > 0.3]).mean() > 0.9


def test_point_correspondences_are_exact_and_complete(batch, item):
    pyr, g = batch["pyramid"], batch["gt"][0]
    nr, nm = pyr.lengths[1].tolist()
    ref, src = pyr.points[1][:nr].double().numpy(), pyr.points[1][nr:].double().numpy()
    corr, inst = g["point_corr"].numpy(), g["point_corr_instance"].numpy()
    poses = item["poses"].double().numpy()
    r = CFG.matching_radius
    d = np.array([np.linalg.norm(ref[i] - _apply(poses[k], src[j])) for (i, j), k in zip(corr, inst)])
    assert (d < r + 1e-6).all()
    for k, p in enumerate(poses):  # every scene point with a posed model point in range has a match
        dd = np.linalg.norm(ref[:, None] - _apply(p, src)[None], axis=-1).min(1)
        has = np.zeros(nr, bool)
        has[corr[inst == k, 0]] = True
        np.testing.assert_array_equal(has, dd < r - 1e-6) if (np.abs(dd - r) > 1e-6).all() else None
        assert has[dd < r - 1e-6].all()


def test_patches_belong_to_their_node(batch):
    pyr, g = batch["pyramid"], batch["gt"][0]
    nr, _ = pyr.lengths[1].tolist()
    ref_m = pyr.points[1][:nr].double().numpy()
    ref_c = pyr.points[-1][: pyr.lengths[-1][0]].double().numpy()
    patch, mask = g["ref_patch"].numpy(), g["ref_patch_mask"].numpy()
    owner = np.linalg.norm(ref_m[:, None] - ref_c[None], axis=-1).argmin(1)
    rows, cols = np.nonzero(mask)
    assert (owner[patch[rows, cols]] == rows).mean() > 0.99  # ties aside, a patch holds its own points
    assert (patch[~mask] == nr).all()


def test_dataloader_batches(item):
    ds = SyntheticSceneDataset("complete", "val", 2, base_seed=5, config=CFG)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=Collate(CFG, backend="torch"))
    out = next(iter(loader))
    assert len(out["gt"]) == 2 and out["pyramid"].lengths[0].numel() == 4
    with pytest.raises(ValueError, match="batch"):
        collate([], CFG)


def test_host_collate_through_spawned_workers(batch):
    """HostCollate in spawned worker processes (the --worker-device cuda loader, here on the CPU): the batch
    arrives whole, on the CPU, equal to a collate in this process."""
    ds = SyntheticSceneDataset("complete", "val", 2, base_seed=5, config=CFG)
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=1, multiprocessing_context="spawn",
                                         collate_fn=HostCollate(CFG, device="cpu", backend="torch"))
    got = list(loader)
    assert len(got) == 2
    want = collate([ds[1]], CFG, backend="torch")
    for a, b in zip(got[1]["pyramid"].points, want["pyramid"].points):
        assert a.device.type == "cpu" and torch.equal(a, b)
    for key, value in want["gt"][0].items():
        assert torch.equal(got[1]["gt"][0][key], value), key


def test_move_batch_reaches_nested_tensors(batch):
    moved = move_batch({"a": [torch.zeros(2), (torch.ones(1, dtype=torch.float64), "x")], "p": batch["pyramid"]},
                       "meta")
    assert moved["a"][0].is_meta and moved["a"][1][0].is_meta and moved["a"][1][0].dtype == torch.float64
    assert moved["a"][1][1] == "x" and isinstance(moved["a"][1], tuple)
    assert all(t.is_meta for t in moved["p"].points + moved["p"].neighbors)
    assert not batch["pyramid"].points[0].is_meta


@pytest.mark.cuda
def test_collate_warp_cuda_matches_torch_cpu(item):
    """Pyramid and GT built by the Warp ops on CUDA equal the torch reference on CPU."""
    warp = collate([item], CFG, device="cuda", backend="warp")
    ref = collate([item], CFG, device="cpu", backend="torch")
    for a, b in zip(warp["pyramid"].lengths, ref["pyramid"].lengths):
        assert torch.equal(a.cpu(), b)
    for key in ("node_labels", "node_knn", "node_knn_mask", "point_corr", "node_corr", "ref_patch"):
        assert torch.equal(warp["gt"][0][key].cpu(), ref["gt"][0][key]), key


def test_datasets_deterministic_and_cached(tmp_path):
    a = SyntheticSceneDataset("complete", "test", 2, base_seed=3, config=CFG, cache_dir=tmp_path)
    first = a[1]
    assert (tmp_path / "complete_test_000004.npz").exists()
    again = SyntheticSceneDataset("complete", "test", 2, base_seed=3, config=CFG)[1]
    assert torch.equal(first["points"], again["points"]) and torch.equal(first["poses"], again["poses"])
    assert torch.equal(a[1]["labels"], first["labels"])  # read back from the cache
    assert len(NpzSceneDataset(tmp_path)) == 1
    with pytest.raises(IndexError):
        a[2]
    with pytest.raises(ValueError, match="protocol"):
        SyntheticSceneDataset("pile", "train", 1)
    with pytest.raises(FileNotFoundError):
        NpzSceneDataset(tmp_path / "none")
