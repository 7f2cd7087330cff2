"""Scene protocols: poses, labels and points agree; copies do not interpenetrate; deterministic by seed."""
import os
import platform
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from miretr_fast.bindings.raycast import RayMesh
from miretr_fast.data.config import DataConfig
from miretr_fast.data.geometry import nearest, transform
from miretr_fast.data.parts import make_part, sample_surface
from miretr_fast.data.scene import Scene
from miretr_fast.data.scene_bin import bin_meshes, camera_rays, make_bin_scene, render_depth, stack_parts
from miretr_fast.data.scene_complete import make_complete_scene

CFG = DataConfig()
SMALL_BIN = replace(CFG, image_size=(200, 150), bin_interior=(0.16, 0.12))


@pytest.fixture(scope="module")
def complete():
    return make_complete_scene("train", 3, CFG, num_instances=5, family="hex_nut")


@pytest.fixture(scope="module")
def bin_scene():
    return make_bin_scene("train", 7, SMALL_BIN, num_instances=10, family="l_bracket")


def test_complete_model_lands_on_its_instance(complete):
    v = CFG.voxel_size
    assert complete.num_instances == 5 and set(np.unique(complete.labels)) == set(range(5))
    for k, pose in enumerate(complete.poses):
        own = complete.points[complete.labels == k]
        d, _ = nearest(transform(pose, complete.model_points.astype(np.float64)), own)
        assert d.mean() < v and d.max() < 2 * v  # one-sided chamfer below the sampling resolution


def test_complete_labels_agree_with_poses_and_copies_are_apart(complete):
    for k, pose in enumerate(complete.poses):
        mesh = RayMesh(transform(pose, complete.mesh_vertices), complete.mesh_faces)
        dist, _ = mesh.closest(complete.points)
        own = complete.labels == k
        assert float(dist[own].max()) < CFG.voxel_size
        assert float(dist[~own].min()) > CFG.voxel_size  # other instances' points are far from copy k
    radius = np.linalg.norm(complete.mesh_vertices, axis=1).max()
    c = complete.poses[:, :3, 3]
    d = np.linalg.norm(c[:, None] - c[None], axis=-1) + np.eye(len(c)) * 1e9
    assert d.min() >= 2 * radius  # bounding spheres disjoint: no intersection possible


def test_bin_visible_parts_land_on_the_model(bin_scene):
    v = SMALL_BIN.voxel_size
    assert set(np.unique(bin_scene.labels)) <= set(range(-1, 10))
    assert (bin_scene.labels == -1).any() and (bin_scene.labels >= 0).any()
    seen = 0
    for k, pose in enumerate(bin_scene.poses):
        own = bin_scene.points[bin_scene.labels == k].astype(np.float64)
        if len(own) == 0:
            assert bin_scene.visibility[k] == 0
            continue
        seen += 1
        back = transform(np.linalg.inv(pose), own)
        d, _ = nearest(back, bin_scene.model_points)
        assert d.mean() < v  # visible-part chamfer, scene -> model
        assert 0 < bin_scene.visibility[k] <= 1
    assert seen >= 3


def test_bin_labels_agree_with_poses(bin_scene):
    tol = SMALL_BIN.voxel_size + 4 * SMALL_BIN.depth_noise
    for k, pose in enumerate(bin_scene.poses):
        own = bin_scene.labels == k
        if own.any():
            dist, _ = RayMesh(transform(pose, bin_scene.mesh_vertices), bin_scene.mesh_faces).closest(bin_scene.points[own])
            assert float(dist.max()) < tol
    bg = bin_scene.points[bin_scene.labels == -1]
    ax, ay = SMALL_BIN.bin_interior[0] / 2, SMALL_BIN.bin_interior[1] / 2
    on_floor = np.abs(bg[:, 2]) < tol
    on_wall = (np.abs(bg[:, 0]) > ax - tol) | (np.abs(bg[:, 1]) > ay - tol)
    assert (on_floor | on_wall).all()


def test_bin_floor_is_seen_wherever_the_camera_sees_it(bin_scene):
    """Floor points exist exactly where a camera ray reaches the floor unoccluded: no empty ring around parts.

    A top-down picture of the cloud shows floor-free bands next to high parts; they are the perspective shadows
    (radially outward of each part, width r * h / (H - h)), not dropped points."""
    v = SMALL_BIN.voxel_size
    origin = bin_scene.camera[:3, 3]
    _, _, dirs = camera_rays(SMALL_BIN, np.random.default_rng(0))  # directions do not depend on the jitter
    t_floor = -origin[2] / dirs[:, 2]
    floor_xy = (origin + dirs * t_floor[:, None])[:, :2]
    ax, ay = SMALL_BIN.bin_interior[0] / 2 - 2 * v, SMALL_BIN.bin_interior[1] / 2 - 2 * v
    inner = (np.abs(floor_xy[:, 0]) < ax) & (np.abs(floor_xy[:, 1]) < ay)
    # occluders: the posed copies and the walls (not the floor slab)
    pieces = [(transform(p, bin_scene.mesh_vertices), bin_scene.mesh_faces) for p in bin_scene.poses]
    pieces += bin_meshes(SMALL_BIN)[1:]
    offsets = np.cumsum([0] + [len(pv) for pv, _ in pieces[:-1]])
    verts = np.concatenate([pv for pv, _ in pieces])
    faces = np.concatenate([pf + o for (_, pf), o in zip(pieces, offsets)])
    face, t = render_depth(verts, faces, origin, dirs)
    seen = ~((face >= 0) & (t < t_floor - 1e-6))  # the ray reaches the floor plane (inside the bin or not)
    visible = inner & seen
    pts = bin_scene.points.astype(np.float64)
    floor = pts[(bin_scene.labels == -1) & (np.abs(pts[:, 2]) < v)]
    floor = floor[(np.abs(floor[:, 0]) < ax) & (np.abs(floor[:, 1]) < ay)]
    flat = lambda xy: np.c_[xy, np.zeros(len(xy))]  # noqa: E731
    # every unoccluded floor ray left a floor point in its voxel (barycenter within one voxel diagonal) ...
    d, _ = nearest(flat(floor_xy[visible]), flat(floor[:, :2]))
    assert d.max() < 1.5 * v
    # ... including right next to the parts (within 1 cm of a copy's footprint) ...
    rng = np.random.default_rng(0)
    footprint = np.concatenate([transform(p, sample_surface(bin_scene.mesh_vertices, bin_scene.mesh_faces, 4000, rng))
                                for p in bin_scene.poses])[:, :2]
    near, _ = nearest(flat(floor_xy[inner]), flat(footprint))
    close = (near > 1e-3) & (near < 1e-2)
    assert visible[inner][close].sum() > 100 and visible[inner][close].mean() > 0.5
    # ... and floor points appear only where the floor is seen (by any ray: a point just inside the inner box
    # can come from rays just outside it)
    d, _ = nearest(flat(floor[:, :2]), flat(floor_xy[seen]))
    assert d.max() < 1.5 * v


def test_bin_copies_do_not_interpenetrate(bin_scene):
    rng = np.random.default_rng(0)
    verts = [transform(p, bin_scene.mesh_vertices) for p in bin_scene.poses]
    for i in range(len(verts)):
        others_v = np.concatenate([v for j, v in enumerate(verts) if j != i])
        others_f = np.concatenate([bin_scene.mesh_faces + len(bin_scene.mesh_vertices) * n for n in range(len(verts) - 1)])
        pts = sample_surface(verts[i], bin_scene.mesh_faces, 3000, rng)
        _, inside = RayMesh(others_v, others_f, winding_number=True).closest(pts)
        assert not bool(inside.any()), f"copy {i} penetrates another copy"
        assert pts[:, 2].min() > 0  # above the floor
        assert np.abs(pts[:, 0]).max() < SMALL_BIN.bin_interior[0] / 2  # inside the walls
        assert np.abs(pts[:, 1]).max() < SMALL_BIN.bin_interior[1] / 2


def _pile(config: DataConfig, k: int, family: str):
    """A ~10 cm part and the poses of ``k`` copies of it stacked in ``config``'s tote; the pile's top (m)."""
    part = make_part(family, np.random.default_rng(3), (0.095, 0.1))
    poses = stack_parts(part, k, config, np.random.default_rng(3))
    return poses, max(float(transform(p, part.vertices)[:, 2].max()) for p in poses)


@pytest.mark.parametrize("family", ["hex_nut", "l_bracket"])
def test_bin_pile_fills_gaps_instead_of_growing_a_tower(family):
    """30 copies of a 10 cm part in the default 24 x 18 cm tote: one random drop per copy builds a tower (about
    1 m); resting each copy at the lowest of ``drop_candidates`` drops keeps the pile at most 60 % as high,
    and a full bin takes only the copies that end below ``max_pile_height``."""
    unlimited = replace(CFG, max_pile_height=10.0)
    one, tower = _pile(replace(unlimited, drop_candidates=1), 30, family)
    many, pile = _pile(unlimited, 30, family)
    assert len(one) == len(many) == 30
    assert tower > 0.6 and pile < 0.6 * tower
    capped, top = _pile(CFG, 30, family)
    assert 1 <= len(capped) < 30 and top <= CFG.max_pile_height


def test_bin_camera_stays_above_the_pile():
    """With the camera set lower than the pile, it rises to camera_clearance above the highest copy, and the
    picture still covers the bin (floor points out to the walls)."""
    low = replace(SMALL_BIN, camera_height=0.02, camera_clearance=0.05)
    scene = make_bin_scene("train", 7, low, num_instances=10, family="l_bracket")
    top = max(float(transform(p, scene.mesh_vertices)[:, 2].max()) for p in scene.poses)
    assert top > 0.02 and scene.camera[2, 3] == pytest.approx(top + 0.05)
    floor = scene.points[(scene.labels == -1) & (np.abs(scene.points[:, 2]) < low.voxel_size)]
    half = np.array(low.bin_interior) / 2
    assert (np.abs(floor[:, :2]).max(0) > half - 0.01).all()
    assert make_bin_scene("train", 7, SMALL_BIN, num_instances=10, family="l_bracket").camera[2, 3] == \
        SMALL_BIN.camera_height  # a pile well below the camera leaves it where it is


def test_bin_stacking_settings_are_checked():
    part = make_part("hex_nut", np.random.default_rng(0), (0.03, 0.04))
    for bad in (dict(drop_candidates=0), dict(drop_candidates=2.5), dict(max_pile_height=0.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            stack_parts(part, 3, replace(CFG, **bad), np.random.default_rng(0))


def _same(a: Scene, b: Scene):
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.model_points, b.model_points)


def test_same_seed_same_scene_and_other_seed_differs(bin_scene, complete):
    _same(bin_scene, make_bin_scene("train", 7, SMALL_BIN, num_instances=10, family="l_bracket"))
    _same(complete, make_complete_scene("train", 3, CFG, num_instances=5, family="hex_nut"))
    other = make_complete_scene("train", 4, CFG, num_instances=5, family="hex_nut")
    assert not np.array_equal(other.poses, complete.poses)


def test_default_draws_respect_protocol_ranges():
    c = make_complete_scene("val", 11, replace(CFG, diameter_range=(0.03, 0.04)))
    assert 4 <= c.num_instances <= 16 and c.split == "val"
    from miretr_fast.data.parts import SPLITS

    assert c.family in SPLITS["val"]


def test_npz_round_trip(tmp_path, bin_scene):
    path = tmp_path / "s.npz"
    bin_scene.save(path)
    back = Scene.load(path)
    _same(bin_scene, back)
    assert back.symmetric == bin_scene.symmetric and back.family == bin_scene.family
    assert back.diameter == bin_scene.diameter and back.protocol == "bin"
    np.save(tmp_path / "x.npy", np.zeros(3))
    np.savez(tmp_path / "bad.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="not a scene"):
        Scene.load(tmp_path / "bad.npz")


def test_bad_arguments():
    with pytest.raises(ValueError, match="split"):
        make_bin_scene("everything", 0, SMALL_BIN)
    with pytest.raises(ValueError, match="seed"):
        make_complete_scene("train", -1)
    with pytest.raises(ValueError, match="num_instances"):
        make_complete_scene("train", 0, num_instances=0)


# The CPU scene of this seed, recorded once (float64 points). The CPU test below regenerates it on every run, so
# the recording cannot go stale silently; the CUDA test compares against it because the GPU machine's Warp
# build has no CPU compiler.
CPU_RECORDING = Path(__file__).parent / "data" / "bin_scene_test_seed2_cpu.npz"
ROOT = Path(__file__).resolve().parents[1]


def record_cpu_scene(path=CPU_RECORDING) -> None:
    """Regenerate the recording: ``python -c "from tests.test_scenes import record_cpu_scene; record_cpu_scene()"``."""
    s = _small_bin_scene("cpu")
    np.savez_compressed(path, points=s.points.astype(np.float64), labels=s.labels, poses=s.poses,
                        visibility=s.visibility)


def _small_bin_scene(device):
    return make_bin_scene("test", 2, SMALL_BIN, device=device, num_instances=12)


def _assert_same_scene(scene, recording):
    """The same pile and, up to rare pixels, the same rendering.

    Poses: the pile is built on the host with host-independent arithmetic (bit-identical for the same part
    mesh); the part meshes themselves use numpy's sin/cos, which differ in the last bits between CPUs, hence
    the 1e-9 tolerance (another pile differs by millimetres). Points: a ray grazing a triangle edge may report
    the other surface on another device (float32 BVH traversal), so up to 0.1 % of the voxels may differ; the
    rest must be the same voxels with the same labels, to 1e-5 m."""
    np.testing.assert_allclose(scene.poses, recording["poses"], rtol=0, atol=1e-9)
    ref_pts, ref_lab = recording["points"].astype(np.float64), recording["labels"]
    n = len(ref_pts)
    assert abs(len(scene.points) - n) <= max(2, n // 1000)
    for a_pts, a_lab, b_pts, b_lab in ((ref_pts, ref_lab, scene.points, scene.labels),
                                       (scene.points, scene.labels, ref_pts, ref_lab)):
        d, idx = nearest(a_pts, b_pts)
        same = (d < 1e-5) & (b_lab[idx] == a_lab)
        assert same.mean() >= 0.999, f"{(~same).sum()} of {len(same)} points differ"
    np.testing.assert_allclose(scene.visibility, recording["visibility"], rtol=0, atol=0.01)


def test_bin_scene_cpu_matches_recording():
    scene = _small_bin_scene("cpu")
    recording = np.load(CPU_RECORDING)
    _assert_same_scene(scene, recording)
    # on the CPU the recording is reproduced exactly (same rays, same machine code path)
    np.testing.assert_array_equal(scene.labels, recording["labels"])


@pytest.mark.cuda
def test_bin_scene_same_on_cpu_and_cuda():
    _assert_same_scene(_small_bin_scene("cuda"), np.load(CPU_RECORDING))


_STACK_SCRIPT = """
import sys
import numpy as np
from miretr_fast.data.parts import Part
from miretr_fast.data.scene_bin import stack_parts
from tests.test_scenes import SMALL_BIN
z = np.load(sys.argv[1])
part = Part("x", z["v"], z["f"], False, 0.05)
np.save(sys.argv[2], stack_parts(part, 20, SMALL_BIN, np.random.default_rng(5)))
"""


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="x86 code-path switches")
def test_stacking_is_bit_identical_across_cpu_code_paths(tmp_path):
    """The pile does not depend on which SIMD / BLAS kernels the host CPU selects: rerun the stacking in a child
    process with numpy's AVX-512 loops off and OpenBLAS forced to its Haswell kernels, compare bit for bit."""
    from miretr_fast.data.parts import make_part
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    part = make_part("l_bracket", np.random.default_rng(1), SMALL_BIN.diameter_range)
    np.savez(tmp_path / "part.npz", v=part.vertices, f=part.faces)
    from miretr_fast.data.scene_bin import stack_parts

    here = stack_parts(part, 20, SMALL_BIN, np.random.default_rng(5))
    off = [f for f in __cpu_dispatch__ if __cpu_features__.get(f) and f not in ("X86_V3", "AVX2", "FMA3")]
    env = dict(os.environ, OPENBLAS_CORETYPE="Haswell", NPY_DISABLE_CPU_FEATURES=" ".join(off))
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    subprocess.run([sys.executable, "-c", _STACK_SCRIPT, str(tmp_path / "part.npz"), str(tmp_path / "p.npy")],
                   cwd=ROOT, env=env, check=True, capture_output=True)
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), here)
