"""SIFT extractor: keypoints and descriptors agree with a known homography between two views."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.features import EXTRACTORS, Extractor, Keypoints, get_extractor
from jaxloc.features.sift import SiftConfig, SiftExtractor, dominant_orientations, root_sift

H, W = 340, 600
MATCH_TOL_PX = 2.0


def _views(rot_deg: float):
    """Two views of a textured plane (skimage astronaut): view B = H_b_a(view A)."""
    import skimage.data

    src = cv2.resize(skimage.data.astronaut(), (W + 200, W + 200), interpolation=cv2.INTER_AREA)
    T_src_a = np.array([[1.0, 0, 100], [0, 1, 100], [0, 0, 1]])  # view A = crop of src
    th = np.deg2rad(rot_deg)
    R = 1.1 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    c = np.array([W / 2, H / 2])
    H_b_a = np.eye(3)
    H_b_a[:2, :2] = R
    H_b_a[:2, 2] = c - R @ c + [15.0, -8.0]
    H_b_a[2, :2] = [2e-4, -1e-4]
    a = cv2.warpPerspective(src, np.linalg.inv(T_src_a), (W, H), flags=cv2.INTER_LINEAR)
    b = cv2.warpPerspective(src, H_b_a @ np.linalg.inv(T_src_a), (W, H), flags=cv2.INTER_LINEAR)
    return a.astype(np.float32) / 255, b.astype(np.float32) / 255, H_b_a


def _mutual_matches(da, db):
    s = da @ db.T
    ab, ba = s.argmax(1), s.argmax(0)
    ia = np.flatnonzero(ba[ab] == np.arange(len(ab)))
    return ia, ab[ia]


def _reproj_err(uv_a, uv_b, H_b_a):
    p = np.c_[uv_a, np.ones(len(uv_a))] @ H_b_a.T
    return np.linalg.norm(p[:, :2] / p[:, 2:] - uv_b, axis=1)


def _correct_matches(ext, a, b, H_b_a, n=1000, use_describe=False):
    ka, kb = ext.detect(a, n), ext.detect(b, n)
    da, db = ka.descriptors, kb.descriptors
    if use_describe:
        da, db = ext.describe(a, ka.uv), ext.describe(b, kb.uv)
    ia, ib = _mutual_matches(da, db)
    err = _reproj_err(ka.uv[ia], kb.uv[ib], H_b_a)
    return len(ia), int((err < MATCH_TOL_PX).sum())


def test_registry_and_protocol():
    ext = get_extractor("sift")
    assert isinstance(ext, Extractor) and ext.name == "sift" and ext.dim == 128
    assert set(EXTRACTORS) == {"sift", "r2d2"}
    with pytest.raises(JaxlocError, match="unknown feature extractor"):
        get_extractor("orb")
    with pytest.raises(JaxlocError, match="--weights PATH"):
        get_extractor("r2d2", weights=None)


def test_detect_shapes_order_and_rootsift_norm():
    a, _, _ = _views(0)
    kp = get_extractor("sift").detect(a, 300)
    assert isinstance(kp, Keypoints) and len(kp) == 300
    assert kp.uv.dtype == np.float32 and kp.descriptors.shape == (300, 128)
    assert np.all(np.diff(kp.scores) <= 0), "scores sorted strongest first"
    np.testing.assert_allclose(np.linalg.norm(kp.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.all(kp.descriptors >= 0)
    # RootSIFT: squares of the descriptor are the L1-normalised SIFT histogram
    np.testing.assert_allclose((kp.descriptors ** 2).sum(1), 1.0, atol=1e-5)
    assert len(np.unique(np.round(kp.uv * 16), axis=0)) == len(kp), "no duplicate positions"
    assert np.all((kp.uv >= 0) & (kp.uv <= [W - 1, H - 1]))


def test_root_sift_closed_form():
    d = np.array([[1.0, 3.0, 0.0, 4.0]], np.float32)
    np.testing.assert_allclose(root_sift(d), np.sqrt(d / 8.0), rtol=1e-6)


def test_keypoints_reproject_under_homography():
    a, b, H_b_a = _views(10)
    ext = get_extractor("sift")
    n_mutual, n_ok = _correct_matches(ext, a, b, H_b_a)
    assert n_mutual >= 200 and n_ok / n_mutual >= 0.8, (n_mutual, n_ok)


def test_describe_at_detected_pixels_matches_detect():
    a, b, H_b_a = _views(10)
    ext = get_extractor("sift")
    ka = ext.detect(a, 300)
    np.testing.assert_allclose(ext.describe(a, ka.uv), ka.descriptors, atol=1e-6)
    n_mutual, n_ok = _correct_matches(ext, a, b, H_b_a, use_describe=True)
    assert n_mutual >= 200 and n_ok / n_mutual >= 0.8, (n_mutual, n_ok)


def test_describe_at_projected_pixels_matches():
    """Map-point use: describe B at H(uv_a) (no detection in B) -> each descriptor's NN is itself."""
    a, b, H_b_a = _views(20)
    ext = get_extractor("sift")
    ka = ext.detect(a, 400)
    p = np.c_[ka.uv, np.ones(len(ka))] @ H_b_a.T
    uv_b = (p[:, :2] / p[:, 2:]).astype(np.float32)
    inside = np.all((uv_b > 40) & (uv_b < [W - 40, H - 40]), axis=1)
    db = ext.describe(b, uv_b[inside])
    nn = (ka.descriptors[inside] @ db.T).argmax(1)
    assert (nn == np.arange(inside.sum())).mean() >= 0.8


def test_oriented_beats_upright_under_roll():
    a, b, H_b_a = _views(30)
    _, ok_oriented = _correct_matches(SiftExtractor(SiftConfig()), a, b, H_b_a)
    _, ok_upright = _correct_matches(SiftExtractor(SiftConfig(upright=True)), a, b, H_b_a)
    assert ok_oriented >= 150 and ok_oriented > 2 * ok_upright, (ok_oriented, ok_upright)


def test_orientation_agrees_with_opencv():
    """Our orientation at OpenCV's own keypoints (their scale) matches OpenCV's angle."""
    a, _, _ = _views(0)
    gray = cv2.cvtColor((a * 255).round().astype(np.uint8), cv2.COLOR_RGB2GRAY)
    kps = [k for k in cv2.SIFT_create().detect(gray, None) if (k.octave & 255) == 0][:100]
    ours = np.array([dominant_orientations(cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0),
                                           np.array([k.pt], np.float32), k.size / 2)[0]
                     for k in kps])
    diff = np.abs((ours - np.array([k.angle for k in kps]) + 180) % 360 - 180)
    assert np.median(diff) < 3.0 and (diff < 10).mean() > 0.8


KEYPOINT_TOL_PX = 1e-3
"""The wrapper's keypoints are OpenCV's own, rescaled: only float32 rounding may differ."""


@pytest.mark.parametrize("first_octave", [-1, 0])
def test_detect_keypoints_are_opencvs(first_octave):
    """detect = cv2.SIFT_create().detect on the grey image (halved by pyrDown for first_octave
    0, coordinates doubled back), strongest first, one per position, the first n kept."""
    a, _, _ = _views(0)
    n = 300
    kp = SiftExtractor(SiftConfig(first_octave=first_octave)).detect(a, n)
    gray = cv2.cvtColor(np.clip(np.rint(a * 255), 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if first_octave == 0:
        gray = cv2.pyrDown(gray)
    ref = sorted(cv2.SIFT_create().detect(gray, None), key=lambda k: -k.response)
    uv_ref, seen = [], set()
    for k in ref:
        key = tuple(np.round(np.float32(k.pt) * 16).astype(int))
        if key not in seen:
            seen.add(key)
            uv_ref.append(k.pt)
    uv_ref = np.array(uv_ref[:n], np.float64) * (2.0 if first_octave == 0 else 1.0)
    assert len(kp.uv) == len(uv_ref) > 100
    # the same set (the wrapper keeps detection order among ties of response)
    d = np.linalg.norm(kp.uv[:, None].astype(np.float64) - uv_ref[None], axis=2).min(1)
    assert d.max() < KEYPOINT_TOL_PX


def test_first_octave_0_keeps_the_coarse_keypoints():
    """Detecting on the halved image finds OpenCV's own (full-image) keypoints of the coarser
    scales: most lie within a pixel of one of them."""
    a, _, _ = _views(0)
    full = SiftExtractor().detect(a, 5000).uv
    half = SiftExtractor(SiftConfig(first_octave=0)).detect(a, 5000).uv
    assert 0.1 * len(full) < len(half) < len(full)
    d = np.linalg.norm(half[:, None] - full[None], axis=2).min(1)
    assert np.median(d) < 1.0
    with pytest.raises(JaxlocError, match="first_octave"):
        SiftExtractor(SiftConfig(first_octave=1))


def test_bad_inputs_are_one_line_errors():
    ext = get_extractor("sift")
    with pytest.raises(JaxlocError, match="expected \\(H, W, 3\\)"):
        ext.detect(np.zeros((10, 10), np.float32), 10)
    with pytest.raises(JaxlocError, match="uint8"):
        ext.detect(np.zeros((20, 20, 3), np.uint8), 10)
    with pytest.raises(JaxlocError, match="\\(M, 2\\)"):
        ext.describe(np.zeros((20, 20, 3), np.float32), np.zeros((4, 3)))
    blank = ext.detect(np.zeros((40, 40, 3), np.float32), 10)
    assert len(blank) == 0 and blank.descriptors.shape == (0, 128)
    assert ext.describe(np.zeros((40, 40, 3), np.float32), np.zeros((0, 2))).shape == (0, 128)
    # flat image -> zero rows (similarity 0 with everything); off-image pixels are clamped
    uv = np.array([[0, 0], [39, 39], [-5, 3], [100, 100]], np.float32)
    np.testing.assert_array_equal(ext.describe(np.zeros((40, 40, 3), np.float32), uv), 0.0)
    rng = np.random.default_rng(0)
    noise = rng.random((40, 40, 3)).astype(np.float32)
    d = ext.describe(noise, uv)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(d[3], ext.describe(noise, np.array([[39, 39]], np.float32))[0])


# --- the faster orientation / dedup against the implementations they replaced -----------------

ORIENTATION_TOL_DEG = 1e-3
"""New vs reference orientation (degrees, circular): the rewrite keeps float32 gradients and
float64 histograms, so only float rounding may differ (measured: bit-identical)."""


def _dominant_orientations_reference(gray, uv_pixels, sigma):
    """The whole-image implementation that ``dominant_orientations`` replaced (kept verbatim)."""
    img = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), sigma)
    h, w = img.shape
    dx = np.zeros_like(img)
    dy = np.zeros_like(img)
    dx[:, 1:-1] = img[:, 2:] - img[:, :-2]
    dy[1:-1, :] = img[:-2, :] - img[2:, :]
    n_bins = 36
    mag = np.hypot(dx, dy)
    mag[0, :] = mag[-1, :] = mag[:, 0] = mag[:, -1] = 0.0
    bins = (np.rint(np.arctan2(dy, dx) * (n_bins / (2 * np.pi))).astype(np.int32) % n_bins)
    r = int(round(4.5 * sigma))
    mag = np.pad(mag, r)
    bins = np.pad(bins, r)
    wp = w + 2 * r
    off = np.arange(-r, r + 1)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    weight = np.exp(-(ox ** 2 + oy ** 2) / (2.0 * (1.5 * sigma) ** 2)).astype(np.float32).ravel()
    offsets = (oy * wp + ox).ravel().astype(np.int64)
    m = uv_pixels.shape[0]
    u = np.clip(np.rint(uv_pixels[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(uv_pixels[:, 1]).astype(np.int64), 0, h - 1)
    lin = ((v + r) * wp + (u + r))[:, None] + offsets[None]
    vals = np.take(mag.ravel(), lin) * weight[None]
    flat = np.take(bins.ravel(), lin) + (np.arange(m, dtype=np.int32) * n_bins)[:, None]
    hist = np.bincount(flat.ravel(), weights=vals.ravel(), minlength=m * n_bins).reshape(m, n_bins)
    hist = ((np.roll(hist, 2, 1) + np.roll(hist, -2, 1)) / 16.0
            + (np.roll(hist, 1, 1) + np.roll(hist, -1, 1)) * (4.0 / 16.0) + hist * (6.0 / 16.0))
    k = hist.argmax(1)
    rows = np.arange(m)
    left, centre, right = hist[rows, (k - 1) % n_bins], hist[rows, k], hist[rows, (k + 1) % n_bins]
    den = left - 2.0 * centre + right
    ok = np.abs(den) > 1e-12
    offset = np.where(ok, 0.5 * (left - right) / np.where(ok, den, 1.0), 0.0)
    peak = np.mod(k + offset, n_bins)
    return np.mod(360.0 - peak * (360.0 / n_bins), 360.0).astype(np.float32)


def _real_images(shared_dir, n=3):
    """A few TUM fr1/rpy frames (float RGB) where the shared data is present, else the
    astronaut views."""
    files = sorted((shared_dir / "data" / "tum-fr1-rpy" / "rgb").glob("*.png"))[::40][:n]
    if not files:
        return [v for v in _views(20)[:2]]
    return [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
            for f in files]


def test_orientations_equal_the_reference(shared_dir):
    """dominant_orientations = the whole-image reference, at detected keypoints (the describe
    path: pyrDown'd image, sigma 3), at random and border pixels, at two more scales."""
    from jaxloc.features.sift import to_gray_uint8

    rng = np.random.default_rng(0)
    ex = SiftExtractor()
    checked = 0
    for rgb in _real_images(shared_dir):
        gray = to_gray_uint8(rgb)
        h, w = gray.shape
        uv = np.concatenate([ex.detect(rgb, 1024).uv,
                             rng.uniform([-3, -3], [w + 3, h + 3], (200, 2)).astype(np.float32),
                             np.array([[0, 0], [w - 1, h - 1], [0, h - 1], [w - 1, 0]], np.float32)])
        for img, pts, sigma in ((cv2.pyrDown(gray), uv / 2, 3.0), (gray, uv, 1.0),
                                (gray.astype(np.float64), uv, 2.5)):
            new = dominant_orientations(img, pts, sigma)
            ref = _dominant_orientations_reference(img, pts, sigma)
            assert new.dtype == np.float32 and new.shape == ref.shape
            diff = np.abs((new.astype(np.float64) - ref + 180.0) % 360.0 - 180.0)
            assert diff.max() <= ORIENTATION_TOL_DEG, (sigma, diff.max(), int((diff > 0).sum()))
            checked += len(pts)
    assert checked > 3000


def test_detect_dedup_equals_the_reference(shared_dir):
    """detect keeps exactly the keypoints (same order, same pixels) the np.unique(axis=0)
    dedup kept, and its descriptors are describe's at them."""
    from jaxloc.features.sift import to_gray_uint8

    ex = SiftExtractor()
    for rgb in _real_images(shared_dir, 2):
        kps = ex._sift.detect(to_gray_uint8(rgb), None)
        uv = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        order = np.argsort(-resp, kind="stable")
        uv, resp = uv[order], resp[order]
        _, first = np.unique(np.round(uv * 16).astype(np.int64), axis=0, return_index=True)
        keep = np.sort(first)[:500]
        kp = ex.detect(rgb, 500)
        np.testing.assert_array_equal(kp.uv, uv[keep])
        np.testing.assert_array_equal(kp.scores, resp[keep])
        np.testing.assert_allclose(kp.descriptors, ex.describe(rgb, kp.uv), atol=1e-6)


# --- the descriptor octave: the default against the implementation it replaced ----------------

def _describe_gray_reference(sift, gray, uv, size=12.0):
    """``_describe_gray`` before the descriptor octave was a setting (kept verbatim, minus the
    empty/upright branches)."""
    h, w = gray.shape
    uv = np.stack([np.clip(uv[:, 0], 0, w - 1), np.clip(uv[:, 1], 0, h - 1)], 1)
    octave = max(0, int(np.floor(np.log2(size / 4.0))))
    small = gray
    for _ in range(octave):
        small = cv2.pyrDown(small)
    angles = dominant_orientations(small, uv / 2 ** octave, size / 2.0 / 2 ** octave)
    kps = [cv2.KeyPoint(float(u), float(v), size, float(a), 0.0, octave)
           for (u, v), a in zip(uv.tolist(), angles.tolist())]
    return root_sift(sift.compute(gray, kps)[1])


def test_default_descriptors_equal_the_reference(shared_dir):
    """The default (and descriptor_octave=1, the same at size 12) gives the former descriptors
    bit for bit, so maps built before stay valid; descriptor_octave=2 samples the coarser
    octave with the same orientation: a different but close descriptor of the same window."""
    from jaxloc.features.sift import to_gray_uint8

    ext, one, two = (SiftExtractor(), SiftExtractor(SiftConfig(descriptor_octave=1)),
                     SiftExtractor(SiftConfig(descriptor_octave=2)))
    assert ext.descriptor_octave == 1 and ext.descriptor_id is None
    for rgb in _real_images(shared_dir, 2):
        kp = ext.detect(rgb, 500)
        ref = _describe_gray_reference(ext._sift, to_gray_uint8(rgb), kp.uv)
        np.testing.assert_array_equal(kp.descriptors, ref)
        np.testing.assert_array_equal(ext.describe(rgb, kp.uv), ref)
        np.testing.assert_array_equal(one.detect(rgb, 500).descriptors, ref)
        kp2 = two.detect(rgb, 500)
        np.testing.assert_array_equal(kp2.uv, kp.uv)
        dot = (kp2.descriptors * ref).sum(1)
        assert 0.9 < np.median(dot) < 0.99 and np.all(dot > 0.5), (np.median(dot), dot.min())
    with pytest.raises(JaxlocError, match="descriptor_octave"):
        SiftExtractor(SiftConfig(descriptor_octave=-1))


@pytest.mark.parametrize("rot_deg", [0, 30])
def test_descriptor_octave_2_still_matches(rot_deg):
    """Correct mutual matches under the known homography with the coarser octave-2
    descriptors: most of the default's."""
    a, b, H_b_a = _views(rot_deg)
    _, ok_default = _correct_matches(SiftExtractor(), a, b, H_b_a)
    _, ok_two = _correct_matches(SiftExtractor(SiftConfig(descriptor_octave=2)), a, b, H_b_a)
    assert ok_two >= 0.8 * ok_default, (ok_two, ok_default)
