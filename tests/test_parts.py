"""Procedural part families: watertight, sized, flagged, split without family leakage, deterministic."""
import numpy as np
import pytest

from miretr_fast.data.parts import FAMILIES, SPLITS, diameter, make_part, random_part, sample_surface


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_family_is_watertight_solid_of_bin_picking_size(family):
    for seed in range(3):
        part = make_part(family, np.random.default_rng(seed))
        mesh = part.trimesh()
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward normals
        assert 0.03 - 1e-9 <= part.diameter <= 0.10 + 1e-9
        assert part.symmetric == FAMILIES[family][1]
        assert np.allclose(0.5 * (part.vertices.min(0) + part.vertices.max(0)), 0, atol=1e-12)


def test_at_least_ten_families_and_disjoint_splits():
    assert len(FAMILIES) >= 10
    train, val, test = (set(SPLITS[s]) for s in ("train", "val", "test"))
    assert not (train & test) and not (train & val) and not (val & test)
    assert train | val | test == set(FAMILIES)
    for s in SPLITS.values():  # every split has symmetric and non-symmetric parts
        assert {FAMILIES[f][1] for f in s} == {True, False}


def test_random_part_is_deterministic_and_from_its_split():
    a = random_part("test", np.random.default_rng(5))
    b = random_part("test", np.random.default_rng(5))
    assert a.family in SPLITS["test"] and a.family == b.family
    np.testing.assert_array_equal(a.vertices, b.vertices)


def test_diameter_and_surface_sampling():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 2) for z in (0, 2)], dtype=float)
    assert diameter(cube) == pytest.approx(3.0)
    part = make_part("washer", np.random.default_rng(0))
    pts = sample_surface(part.vertices, part.faces, 2000, np.random.default_rng(1))
    from miretr_fast.bindings.raycast import RayMesh

    dist, _ = RayMesh(part.vertices, part.faces).closest(pts)
    assert float(dist.max()) < 1e-6  # samples lie on the surface


def test_bad_names():
    with pytest.raises(ValueError, match="family"):
        make_part("teapot", np.random.default_rng(0))
    with pytest.raises(ValueError, match="split"):
        random_part("holdout", np.random.default_rng(0))
