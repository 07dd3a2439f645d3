"""Point cloud: back-projection against a known plane, voxel downsampling vs brute force."""

import numpy as np
import pytest

from jaxloc.configs import PointCloudConfig
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, se3_exp
from jaxloc.pointcloud import (PointCloud, backproject, build_point_cloud, depth_edges, keypoint_depth,
                               sample_bilinear, voxel_downsample)

from _map_fixtures import PLANE_Z, PatchExtractor, plane_scene

_TOL_M = 1e-5


def test_backproject_plane_known_pose():
    cam = Camera.create(50.0, 55.0, 15.5, 11.5, 32, 24)
    T = np.asarray(se3_exp(np.array([0.3, -0.2, 0.5, 0.1, -0.2, 0.05])), np.float64)
    depth = np.full((24, 32), 1.7, np.float32)
    depth[0, 0] = 0.0          # invalid
    depth[1, 1] = np.nan       # invalid
    xyz, uv = backproject(cam, T, depth)
    assert xyz.shape == (24 * 32 - 2, 3)
    # every point is on the plane z_cam = 1.7 of this camera, on the ray of its pixel
    x_cam = (xyz - T[:3, 3]) @ T[:3, :3]
    np.testing.assert_allclose(x_cam[:, 2], 1.7, atol=_TOL_M)
    np.testing.assert_allclose(x_cam[:, 0] / x_cam[:, 2] * 50.0 + 15.5, uv[:, 0], atol=1e-3)
    np.testing.assert_allclose(x_cam[:, 1] / x_cam[:, 2] * 55.0 + 11.5, uv[:, 1], atol=1e-3)


def test_backproject_stride_and_max_depth():
    cam = Camera.create(10.0, 10.0, 4.5, 4.5, 10, 10)
    depth = np.full((10, 10), 2.0, np.float32)
    depth[:, 5:] = 30.0
    xyz, uv = backproject(cam, np.eye(4), depth, stride=2, max_depth=20.0)
    assert len(xyz) == 5 * 3  # columns 0, 2, 4 valid
    assert np.all(uv % 2 == 0)


def test_voxel_downsample_matches_brute_force():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.3, 0.5, (3000, 3)).astype(np.float32)
    v = 0.1
    keep = voxel_downsample(xyz, v)
    cells = np.floor(xyz / v).astype(int)
    uniq = {tuple(c) for c in cells}
    assert len(keep) == len(uniq)
    assert len({tuple(c) for c in cells[keep]}) == len(uniq)  # one per voxel
    # brute force: the kept point of each voxel is the one closest to the voxel centre
    d2 = np.sum((xyz - (cells + 0.5) * v) ** 2, 1)
    for i in keep[:200]:
        same = np.all(cells == cells[i], 1)
        assert d2[i] <= d2[same].min() + 1e-12


def test_bilinear_and_keypoint_depth():
    img = np.arange(12, dtype=np.float32).reshape(3, 4, 1)
    np.testing.assert_allclose(sample_bilinear(img, np.array([[1.5, 0.5]]))[0, 0], 3.5)
    depth = np.full((5, 5), 2.0, np.float32)
    depth[:, 3:] = 4.0  # depth edge between columns 2 and 3
    z = keypoint_depth(depth, np.array([[1.0, 2.0], [2.0, 2.0], [4.0, 2.0]], np.float32))
    np.testing.assert_allclose(z, [2.0, 0.0, 4.0])


def test_build_point_cloud_on_plane(tmp_path):
    scene = plane_scene(4)
    refs = scene.references
    cfg = PointCloudConfig(voxel_size=0.06, pixel_stride=1, keypoints_per_frame=20)
    cloud = build_point_cloud([f.rgb() for f in refs], [f.depth() for f in refs],
                              [f.camera for f in refs], [f.T_world_cam for f in refs],
                              PatchExtractor(), cfg)
    np.testing.assert_allclose(cloud.xyz_world[:, 2], PLANE_Z, atol=_TOL_M)
    assert cloud.is_keypoint.sum() == 4 * 20
    assert not cloud.is_keypoint[: (~cloud.is_keypoint).sum()].any()  # dense points first
    np.testing.assert_allclose(np.linalg.norm(cloud.descriptors, axis=1), 1.0, atol=1e-4)
    assert np.all((cloud.rgb >= 0) & (cloud.rgb <= 1))
    # dense points: one per voxel
    dense = cloud.xyz_world[~cloud.is_keypoint]
    assert len({tuple(c) for c in np.floor(dense / cloud.voxel_size).astype(int)}) == len(dense)
    # the descriptor is the extractor's at the source pixel
    i = 7
    k = cloud.source[i]
    want = PatchExtractor().describe(refs[k].rgb(), cloud.uv_source[i:i + 1])
    np.testing.assert_allclose(cloud.descriptors[i], want[0], atol=1e-6)
    cloud.save(tmp_path / "pc.npz")
    again = PointCloud.load(tmp_path / "pc.npz")
    np.testing.assert_array_equal(again.xyz_world, cloud.xyz_world)


def test_max_points_grows_voxel():
    scene = plane_scene(2)
    refs = scene.references
    cfg = PointCloudConfig(voxel_size=0.01, max_dense_points=300, pixel_stride=1,
                           keypoints_per_frame=0)
    cloud = build_point_cloud([f.rgb() for f in refs], [f.depth() for f in refs],
                              [f.camera for f in refs], [f.T_world_cam for f in refs],
                              PatchExtractor(), cfg)
    assert cloud.num_points <= 300 and cloud.voxel_size > 0.01


def test_empty_depth_is_one_line_error(tmp_path):
    scene = plane_scene(3, depth_ok=False)
    refs = scene.references
    with pytest.raises(JaxlocError, match="no valid depth") as e:
        build_point_cloud([f.rgb() for f in refs], [f.depth() for f in refs],
                          [f.camera for f in refs], [f.T_world_cam for f in refs],
                          PatchExtractor(), PointCloudConfig())
    assert "\n" not in str(e.value)
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(JaxlocError, match="cannot read point cloud"):
        PointCloud.load(tmp_path / "bad.npz")


def test_extract_patches_centre_and_jacobian():
    from jaxloc.pointcloud import extract_patches

    cam = Camera.create(50.0, 55.0, 15.5, 11.5, 32, 24)
    T = np.asarray(se3_exp(np.array([0.1, 0.2, -0.3, 0.2, -0.1, 0.3])), np.float64)
    rng = np.random.default_rng(0)
    img = rng.uniform(size=(24, 32, 3)).astype(np.float32)
    uv = np.array([[10.0, 8.0], [20.0, 12.0]], np.float32)
    depth = np.full((24, 32), 1.5, np.float32)
    xyz, uv_all = backproject(cam, T, depth)
    sel = [int(np.nonzero((uv_all == u).all(1))[0][0]) for u in uv]
    patch, A, mask = extract_patches(img, cam, T, uv, xyz[sel], half=1)
    np.testing.assert_array_equal(mask, 2**9 - 1)                      # no depth: all 9 set
    np.testing.assert_allclose(patch[:, 1, 1] / 255.0, img[[8, 12], [10, 20]], atol=0.5 / 255)
    np.testing.assert_allclose(patch[0, 0, 2] / 255.0, img[7, 11], atol=0.5 / 255)  # row -1, col +1
    # A = d(u, v)/d x_world, against central finite differences of the projection
    T_cw = np.linalg.inv(T)
    def proj(x):
        pc = x @ T_cw[:3, :3].T + T_cw[:3, 3]
        return np.array([50.0 * pc[0] / pc[2] + 15.5, 55.0 * pc[1] / pc[2] + 11.5])
    h = 1e-5
    fd = np.stack([(proj(xyz[sel[0]] + h * e) - proj(xyz[sel[0]] - h * e)) / (2 * h)
                   for e in np.eye(3)], -1)
    np.testing.assert_allclose(A[0], fd, rtol=1e-4, atol=1e-3)


def test_fit_normals_tilted_plane_and_depth_edge():
    from jaxloc.pointcloud import fit_normals

    cam = Camera.create(60.0, 60.0, 23.5, 17.5, 48, 36)
    T = np.asarray(se3_exp(np.array([0.2, -0.1, 0.3, 0.1, 0.2, -0.15])), np.float64)
    # plane n_cam . X = -1.8 in the camera frame (n_cam faces the camera at the origin):
    # z(u, v) = -1.8 / (n_cam . K^-1 [u, v, 1])
    n_cam = np.array([0.3, -0.2, -1.0])
    n_cam /= np.linalg.norm(n_cam)
    v, u = np.mgrid[0:36, 0:48].astype(np.float64)
    ray = np.stack([(u - 23.5) / 60.0, (v - 17.5) / 60.0, np.ones_like(u)], -1)
    depth = (-1.8 / (ray @ n_cam)).astype(np.float32)
    assert np.all(depth > 0)
    uv = np.array([[10.0, 8.0], [30.0, 20.0], [40.0, 30.0]], np.float32)
    n = fit_normals(depth, cam, T, uv, voxel_size=0.05)
    want = n_cam @ T[:3, :3].T
    want = want / np.linalg.norm(want)
    np.testing.assert_allclose(n, np.tile(want, (3, 1)), atol=1e-4)   # faces the camera
    # an isolated valid pixel (no same-surface neighbours): the reversed viewing ray
    lone = np.zeros_like(depth)
    lone[8, 10] = 2.0
    n1 = fit_normals(lone, cam, T, uv[:1], voxel_size=0.05)
    r = np.array([(10 - 23.5) / 60.0, (8 - 17.5) / 60.0, 1.0])
    np.testing.assert_allclose(n1[0], -(r / np.linalg.norm(r)) @ T[:3, :3].T, atol=1e-5)


def test_patch_mask_marks_the_texels_beyond_a_depth_edge_not_a_slanted_plane():
    from jaxloc.pointcloud import extract_patches, fit_normals

    cam = Camera.create(60.0, 60.0, 23.5, 17.5, 48, 36)
    T = np.eye(4)
    v, u = np.mgrid[0:36, 0:48].astype(np.float64)
    # a plane slanted 70 deg to the view: its depth changes by ~8 % across a 7-pixel patch
    ray = np.stack([(u - 23.5) / 60.0, (v - 17.5) / 60.0, np.ones_like(u)], -1)
    n_cam = np.array([np.sin(np.radians(70)), 0.0, -np.cos(np.radians(70))])
    slanted = (-1.0 / (ray @ n_cam)).astype(np.float32)
    uv = np.array([[24.0, 18.0]], np.float32)
    xyz, uv_all = backproject(cam, T, slanted)
    sel = [int(np.nonzero((uv_all == uv[0]).all(1))[0][0])]
    img = np.zeros((36, 48, 3), np.float32)
    nrm = fit_normals(slanted, cam, T, uv, voxel_size=0.05)
    _, _, mask = extract_patches(img, cam, T, uv, xyz[sel], 3, slanted, nrm)
    np.testing.assert_array_equal(mask, [[2**32 - 1, 2**17 - 1]])    # all 49 texels own surface
    # a fronto-parallel plane at 2 m whose columns u >= 26 are a wall at 3 m behind an edge
    edge = np.full((36, 48), 2.0, np.float32)
    edge[:, 26:] = 3.0
    xyz, uv_all = backproject(cam, T, edge)
    sel = [int(np.nonzero((uv_all == uv[0]).all(1))[0][0])]
    nrm = fit_normals(edge, cam, T, uv, voxel_size=0.05)
    _, _, mask = extract_patches(img, cam, T, uv, xyz[sel], 3, edge, nrm)
    bits = np.array([(int(mask[0, j // 32]) >> (j % 32)) & 1 for j in range(49)]).reshape(7, 7)
    np.testing.assert_array_equal(bits, np.tile((np.arange(7) - 3 + 24 < 26), (7, 1)))


@pytest.mark.parametrize("chunk", [1, 7, 100, 10_000])
def test_chunked_voxel_downsample_equals_the_one_pass(chunk):
    from jaxloc.pointcloud import voxel_downsample_chunked

    rng = np.random.default_rng(3)
    xyz = rng.uniform(-0.3, 0.5, (500, 3)).astype(np.float32)
    xyz[100:150] = xyz[:50]                    # exact duplicates: ties broken by the lower row
    xyz[200:220] = np.float32(0.05)            # many points on one voxel centre
    np.testing.assert_array_equal(voxel_downsample_chunked(xyz, 0.1, chunk),
                                  voxel_downsample(xyz, 0.1))


def _step_with_flying_pixels():
    """A 1 m foreground (left) in front of a 2 m wall, a slanted (but smooth) wall, a column
    of flying pixels halfway between them at the step, and a hole in the wall."""
    H, W = 40, 60
    v, u = np.mgrid[0:H, 0:W]
    depth = (2.0 + 0.004 * u).astype(np.float32)    # slanted wall: 0.2 % per pixel, smooth
    depth[:, :20] = 1.0
    flying = np.zeros((H, W), bool)
    flying[:, 20] = True
    depth[flying] = 1.5                           # the sensor's interpolation across the step
    depth[30:35, 40:45] = 0.0                     # a hole
    return depth, flying


def test_depth_edges_flag_flying_pixels_and_hole_borders_not_a_slanted_wall():
    depth, flying = _step_with_flying_pixels()
    edge = depth_edges(depth, 0.05, 1)
    assert edge[flying].all()
    # exactly the pixels within 1 px of the flying column or of the hole, and nothing else
    want = np.zeros_like(flying)
    want[:, 19:22] = True
    hole = depth == 0
    near_hole = np.zeros_like(hole)
    near_hole[29:36, 39:46] = True
    want = (want | near_hole) & ~hole
    np.testing.assert_array_equal(edge, want)
    assert not depth_edges(depth, 0.05, 0).any()


def test_backproject_drops_flying_pixels_from_the_cloud():
    """No back-projected point lies in the free space between the two surfaces."""
    depth, flying = _step_with_flying_pixels()
    cam = Camera.create(50.0, 50.0, 29.5, 19.5, 60, 40)
    xyz_all, _ = backproject(cam, np.eye(4), depth)
    xyz, uv = backproject(cam, np.eye(4), depth, edge_rel=0.05, edge_px=1)
    between = lambda p: (p[:, 2] > 1.05) & (p[:, 2] < 1.95)  # noqa: E731
    assert between(xyz_all).sum() == flying.sum()
    assert between(xyz).sum() == 0
    assert len(xyz) == int(((depth > 0) & ~depth_edges(depth, 0.05, 1)).sum())


def test_extract_patches_span_spreads_texels():
    """With ``span``, a near point's texels are ``span f / (2h z)`` pixels apart and its
    Jacobian maps metres to those texels (closed form, fronto-parallel plane)."""
    from jaxloc.pointcloud import extract_patches

    cam = Camera.create(50.0, 50.0, 15.5, 11.5, 32, 24)
    T = np.eye(4)
    img = np.zeros((24, 32, 3), np.float32)
    img[..., 0] = np.arange(32, dtype=np.float32)[None, :] / 40.0      # red = column / 40
    z = 1.0
    uv = np.array([[15.0, 11.0]], np.float32)
    xyz = np.array([[(15.0 - 15.5) / 50.0 * z, (11.0 - 11.5) / 50.0 * z, z]], np.float32)
    # h = 1, span 0.08 m at z = 1: 0.08 * 50 / 2 = 2 pixels a texel
    patch, A, _ = extract_patches(img, cam, T, uv, xyz, half=1, span=0.08)
    np.testing.assert_allclose(patch[0, 1, :, 0] / 255.0 * 40.0, [13.0, 15.0, 17.0], atol=0.2)
    _, A1, _ = extract_patches(img, cam, T, uv, xyz, half=1)
    np.testing.assert_allclose(A, A1 / 2.0, rtol=1e-5)
    # a far point (1 pixel already spans more than span / 2h) keeps one pixel a texel
    _, A_far, _ = extract_patches(img, cam, T, uv, xyz, half=1, span=0.01)
    np.testing.assert_allclose(A_far, A1, rtol=1e-6)


def test_uncovered_against_a_known_plane():
    """Pixels behind an earlier frame's points within the tolerance are covered; pixels
    where no earlier point projects, or far off its depth, are not."""
    from jaxloc.pointcloud import uncovered

    cam = Camera.create(50.0, 50.0, 15.5, 11.5, 32, 24)
    T = np.eye(4)
    # earlier points: the plane z = 1 seen in the left half of the image (columns < 12)
    v, u = np.mgrid[0:24, 0:12]
    uv_e = np.stack([u.ravel(), v.ravel()], -1).astype(np.float32)
    z_e = np.ones(len(uv_e), np.float32)
    xyz_e = np.stack([(uv_e[:, 0] - 15.5) / 50.0, (uv_e[:, 1] - 11.5) / 50.0, z_e], -1)
    uv = np.array([[2.0, 5.0], [2.0, 5.0], [30.0, 5.0], [2.0, 5.0]], np.float32)
    z = np.array([1.03, 1.5, 1.0, 0.5], np.float32)
    keep = uncovered(cam, T, uv, z, xyz_e, rel_tol=0.08)
    np.testing.assert_array_equal(keep, [False, True, True, True])
    assert uncovered(cam, T, uv, z, np.zeros((0, 3), np.float32), 0.08).all()
