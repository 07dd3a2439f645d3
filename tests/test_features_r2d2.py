"""R2D2 port vs the original's outputs (../shared/r2d2/reference), checkpoint loader, CLI."""

from __future__ import annotations

import collections
import contextlib
import io
import pickle
import sys
import types
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.features import Extractor, get_extractor
from jaxloc.features import r2d2
from jaxloc.features.torch_checkpoint import load_torch_checkpoint

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
R2D2_DIR = SHARED / "r2d2"
DENSE_TOL = 1e-4        # dense maps vs the original network (measured ~1e-6)
DESC_TOL = 1e-3         # keypoint descriptors vs the original (measured ~1e-6)
KEYPOINT_AGREEMENT = 0.99
FOLD_TOL = 1e-5         # BN-folded network vs conv + explicit BN, float32 (rounding only)

needs_shared = pytest.mark.skipif(not (R2D2_DIR / "weights").is_dir(),
                                  reason=f"R2D2 weights/references not found in {R2D2_DIR}")


def _weights(model: str, ext: str = "pt") -> Path:
    return R2D2_DIR / "weights" / f"r2d2_WASF_{model}.{ext}"


@pytest.fixture(scope="module")
def extractors():
    cache = {}

    def get(model: str, config=r2d2.QUERY_CONFIG):
        if model not in cache:
            cache[model] = r2d2.R2D2Extractor.from_checkpoint(_weights(model))
        ext = cache[model]
        return r2d2.R2D2Extractor(ext.variables, ext.mchan, config)

    return get


# ----------------------------------------------------------------------------- loader

@needs_shared
@pytest.mark.parametrize("model", ["N16", "N8_big"])
def test_pt_and_npz_give_identical_arrays(model):
    sd_pt, net = r2d2.load_state_dict(_weights(model, "pt"))
    sd_npz, net_npz = r2d2.load_state_dict(_weights(model, "npz"))
    assert net == ("Quad_L2Net_ConfCFS()" if model == "N16" else "Quad_L2Net_ConfCFS(mchan=6)")
    assert net_npz is None and sorted(sd_pt) == sorted(sd_npz)
    for k in sd_npz:
        assert sd_pt[k].dtype == sd_npz[k].dtype and sd_pt[k].shape == sd_npz[k].shape, k
        np.testing.assert_array_equal(sd_pt[k], sd_npz[k], err_msg=k)


@contextlib.contextmanager
def _fake_torch_modules():
    """Just enough of a ``torch`` namespace for pickle to write torch-style GLOBAL opcodes."""
    torch_mod, utils_mod = types.ModuleType("torch"), types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args):
        raise AssertionError("only used for pickling")

    _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
    utils_mod._rebuild_tensor_v2 = _rebuild_tensor_v2
    storages = {}
    for name in ("FloatStorage", "LongStorage"):
        cls = type(name, (), {"__module__": "torch"})
        setattr(torch_mod, name, cls)
        storages[name] = cls
    torch_mod._utils = utils_mod
    saved = {k: sys.modules.get(k) for k in ("torch", "torch._utils")}
    sys.modules.update({"torch": torch_mod, "torch._utils": utils_mod})
    try:
        yield _rebuild_tensor_v2, storages
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _write_zip_checkpoint(sd: dict[str, np.ndarray], path: Path, net: str) -> None:
    """Write ``sd`` in torch's zip layout (archive/data.pkl + archive/data/<key>), as torch.save."""
    blobs = {}

    class Storage:
        def __init__(self, arr, cls):
            self.key, self.arr, self.cls = str(len(blobs)), arr, cls
            blobs[self.key] = arr.astype(arr.dtype.newbyteorder("<")).tobytes()

    class Tensor:
        def __init__(self, arr, rebuild, cls):
            self.arr, self.rebuild, self.storage = arr, rebuild, Storage(arr, cls)

        def __reduce__(self):
            stride = tuple(s // self.arr.itemsize for s in self.arr.strides)
            return (self.rebuild, (self.storage, 0, self.arr.shape, stride, False,
                                   collections.OrderedDict()))

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, Storage):
                return ("storage", obj.cls, obj.key, "cpu", obj.arr.size)
            return None

    with _fake_torch_modules() as (rebuild, storage_cls):
        state = collections.OrderedDict()
        for k, v in sd.items():
            v = np.ascontiguousarray(v)
            cls = storage_cls["LongStorage" if v.dtype == np.int64 else "FloatStorage"]
            state["module." + k] = Tensor(v, rebuild, cls)
        buf = io.BytesIO()
        Pickler(buf, protocol=2).dump({"net": net, "state_dict": state})
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", buf.getvalue())
        for key, blob in blobs.items():
            zf.writestr(f"archive/data/{key}", blob)
        zf.writestr("archive/version", "3\n")


@needs_shared
def test_zip_layout_checkpoint_loads_the_same(tmp_path):
    sd, _ = r2d2.load_state_dict(_weights("N16", "npz"))
    path = tmp_path / "zip_layout.pt"
    _write_zip_checkpoint(sd, path, "Quad_L2Net_ConfCFS()")
    assert zipfile.is_zipfile(path)
    sd_zip, net = r2d2.load_state_dict(path)
    assert net == "Quad_L2Net_ConfCFS()" and sorted(sd_zip) == sorted(sd)
    for k in sd:
        np.testing.assert_array_equal(sd_zip[k], sd[k], err_msg=k)
    r2d2.R2D2Extractor.from_checkpoint(path)


def test_loader_rejects_foreign_and_corrupt_files(tmp_path):
    evil = tmp_path / "evil.pt"
    evil.write_bytes(b"\x80\x02cos\nsystem\nX\x04\x00\x00\x00trueq\x00\x85R.")
    with pytest.raises(JaxlocError, match="refusing to unpickle os.system"):
        load_torch_checkpoint(evil)
    evil_zip = tmp_path / "evil_zip.pt"
    with zipfile.ZipFile(evil_zip, "w") as zf:
        zf.writestr("archive/data.pkl", b"\x80\x02cbuiltins\neval\nX\x01\x00\x00\x001\x85R.")
    with pytest.raises(JaxlocError, match="refusing to unpickle builtins.eval"):
        load_torch_checkpoint(evil_zip)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(JaxlocError, match="junk.pt"):
        load_torch_checkpoint(junk)
    with pytest.raises(JaxlocError, match="not found"):
        get_extractor("r2d2", weights=str(tmp_path / "missing.pt"))
    bad_npz = tmp_path / "bad.npz"
    np.savez(bad_npz, something=np.zeros(3))
    with pytest.raises(JaxlocError, match="not a Quad_L2Net_ConfCFS"):
        get_extractor("r2d2", weights=str(bad_npz))
    with pytest.raises(JaxlocError, match="--weights PATH"):
        get_extractor("r2d2")


@needs_shared
def test_truncated_checkpoint_is_an_error(tmp_path):
    raw = _weights("N16").read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(JaxlocError, match="truncated"):
        load_torch_checkpoint(cut)


# ----------------------------------------------------------------------------- dense network

@needs_shared
@pytest.mark.parametrize("model", ["N16", "N8_big"])
def test_dense_outputs_match_reference_128(model, extractors):
    ref = np.load(R2D2_DIR / "reference" / f"boat.png.128x128.r2d2_WASF_{model}.npz")
    x = ref["input_norm"][0].transpose(1, 2, 0)
    # our preprocessing on the same uint8 image gives the reference network input
    np.testing.assert_allclose(r2d2.normalise_rgb(ref["input_rgb_uint8"].astype(np.float32) / 255),
                               x, atol=1e-6)
    ext = extractors(model)
    out = r2d2._forward(ext.variables, jnp.asarray(x), ext.mchan, 0.7, 0.7)
    unfolded = r2d2.unfolded_forward(r2d2.load_state_dict(_weights(model, "npz"))[0], jnp.asarray(x))
    for key, want in (("descriptors", ref["descriptors"][0].transpose(1, 2, 0)),
                      ("reliability", ref["reliability"][0, 0]),
                      ("repeatability", ref["repeatability"][0, 0])):
        np.testing.assert_allclose(np.asarray(out[key]), want, atol=DENSE_TOL, err_msg=key)
        np.testing.assert_allclose(np.asarray(unfolded[key]), want, atol=DENSE_TOL, err_msg=key)


def _random_state_dict(mchan: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A Quad_L2Net_ConfCFS state dict with random weights and BN statistics far from (0, 1)."""
    rng = np.random.default_rng(seed)
    sd, cin = {}, 3
    for conv, mult, k, _, bn, _ in r2d2._LAYERS:
        cout = 128 if mult is None else mult * mchan
        sd[f"ops.{conv}.weight"] = (rng.normal(size=(cout, cin, k, k)) / np.sqrt(k * k * cin)).astype(np.float32)
        sd[f"ops.{conv}.bias"] = rng.normal(scale=0.1, size=cout).astype(np.float32)
        if bn is not None:
            sd[f"ops.{bn}.running_mean"] = rng.normal(scale=0.5, size=cout).astype(np.float32)
            sd[f"ops.{bn}.running_var"] = rng.uniform(0.05, 4.0, size=cout).astype(np.float32)
        cin = cout
    for head, n in (("clf", 2), ("sal", 1)):
        sd[f"{head}.weight"] = (rng.normal(size=(n, 128, 1, 1)) / 30).astype(np.float32)
        sd[f"{head}.bias"] = rng.normal(scale=0.1, size=n).astype(np.float32)
    return sd


def test_batchnorm_folding_matches_conv_then_batchnorm():
    """The network runs with each BN folded into its conv; on random weights and BN statistics
    far from the identity it reproduces conv + explicit BN to float32 rounding, and the fold
    itself is exact in closed form on one conv."""
    sd = _random_state_dict(mchan=2)
    variables, mchan = r2d2.variables_from_state_dict(sd)
    assert mchan == 2 and set(variables) == {"params"}
    x = np.random.default_rng(1).normal(size=(40, 56, 3)).astype(np.float32)
    out = r2d2._forward(variables, jnp.asarray(x), mchan, 0.7, 0.7)
    want = r2d2.unfolded_forward(sd, jnp.asarray(x))
    for key in want:
        np.testing.assert_allclose(np.asarray(out[key]), np.asarray(want[key]), atol=FOLD_TOL,
                                   err_msg=key)
    w, b = r2d2.fold_batchnorm(np.full((1, 1, 1, 1), 2.0), np.array([1.0]), np.array([3.0]),
                               np.array([4.0 - 1e-5]))
    np.testing.assert_allclose([w.item(), b.item()], [1.0, -1.0], rtol=1e-6)


def test_resize_matches_torch_bilinear_closed_form():
    """F.interpolate(bilinear, align_corners=False) on a ramp: exact values for a 4 -> 3 shrink
    (src = 4/3 (i + 0.5) - 0.5 clamped at 0) and the identity at the same size."""
    img = np.arange(16, dtype=np.float32).reshape(4, 4, 1)
    out = r2d2.resize_bilinear(img, 3, 3)[..., 0]
    src = np.maximum(4 / 3 * (np.arange(3) + 0.5) - 0.5, 0)
    np.testing.assert_allclose(out, src[:, None] * 4 + src[None, :], atol=1e-5)
    np.testing.assert_array_equal(r2d2.resize_bilinear(img, 4, 4), img)


# ----------------------------------------------------------------------------- keypoints

def _agreement(xys, desc, scores, ref):
    """Fraction of the reference keypoints we reproduce, and max diffs on those."""
    rk = ref["keypoints"]
    ours = {tuple(np.round(r, 3)): i for i, r in enumerate(xys)}
    pairs = [(ours[t], j) for j, t in enumerate(map(lambda r: tuple(np.round(r, 3)), rk)) if t in ours]
    a, b = np.array(pairs).T
    return (len(pairs) / len(rk), np.abs(desc[a] - ref["descriptors"][b]).max(),
            np.abs(scores[a] - ref["scores"][b]).max())


def _run_reference_case(extractors, image, model, ref_name, config):
    from jaxloc.data.types import read_image_rgb

    ref = np.load(R2D2_DIR / "reference" / ref_name)
    rgb = read_image_rgb(R2D2_DIR / "reference" / image)
    assert tuple(ref["imsize"]) == (rgb.shape[1], rgb.shape[0])
    ext = extractors(model)
    xys, desc, scores = r2d2.extract_keypoints(ext.variables, ext.mchan, r2d2.normalise_rgb(rgb),
                                               config)
    assert xys.shape == ref["keypoints"].shape and np.all(np.diff(scores) >= 0)
    agree, ddesc, dscore = _agreement(xys, desc, scores, ref)
    assert agree >= KEYPOINT_AGREEMENT, agree
    assert ddesc < DESC_TOL and dscore < DESC_TOL, (ddesc, dscore)
    return xys, desc, scores


@needs_shared
def test_singlescale_top800_matches_reference(extractors):
    """PNeRFLoc's query settings (--scale-f 5 --max-size 2000 --top-k 800) with N8_big."""
    cfg = r2d2.R2D2Config(top_k=800, scale_f=5, max_size=2000)
    assert cfg == r2d2.QUERY_CONFIG
    xys, _, _ = _run_reference_case(extractors, "boat.png", "N8_big",
                                    "boat.png.r2d2_WASF_N8_big.singlescale_top800.npz", cfg)
    assert np.all(xys[:, 2] == 32)


@needs_shared
@pytest.mark.slow
@pytest.mark.parametrize("image", ["boat.png", "brooklyn.png"])
def test_multiscale_top5000_matches_reference(extractors, image):
    _run_reference_case(extractors, image, "N16", f"{image}.r2d2_WASF_N16.multiscale_top5000.npz",
                        r2d2.R2D2Config())


# ----------------------------------------------------------------------------- extractor API

@needs_shared
def test_extractor_detect_and_describe_agree(extractors):
    """detect = single scale, strongest first; describe at the detected (integer) pixels
    reproduces the descriptors; at half-pixel offsets it is the normalised bilinear blend;
    outside the image it clamps to the border."""
    import cv2

    ext = extractors("N16")
    assert isinstance(ext, Extractor) and ext.dim == 128
    rgb = cv2.resize(cv2.imread(str(R2D2_DIR / "reference" / "boat.png"))[:, :, ::-1],
                     (288, 176), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    kp = ext.detect(rgb, 100)
    assert 0 < len(kp) <= 100 and np.all(np.diff(kp.scores) <= 0)
    np.testing.assert_allclose(np.linalg.norm(kp.descriptors, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(ext.describe(rgb, kp.uv), kp.descriptors, atol=1e-5)
    dense = np.asarray(ext.dense(rgb)["descriptors"])
    uv = np.array([[10.5, 20.0], [0.0, 0.0], [287.0, 175.0], [-3.0, 400.0]], np.float32)
    blend = dense[20, 10] + dense[20, 11]
    want = np.stack([blend / np.linalg.norm(blend), dense[0, 0], dense[175, 287], dense[175, 0]])
    np.testing.assert_allclose(ext.describe(rgb, uv), want, atol=1e-5)


# ----------------------------------------------------------------------------- CLI

def test_cli_errors_are_one_line(tmp_path, capsys):
    assert r2d2.main([str(tmp_path / "nope.png"), "--weights", str(tmp_path / "w.pt"),
                      "--dense", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nope.png" in err and "not found" in err
    img = tmp_path / "img.png"
    import cv2
    cv2.imwrite(str(img), np.zeros((32, 32, 3), np.uint8))
    assert r2d2.main([str(img), "--weights", str(tmp_path / "w.pt"),
                      "--dense", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "w.pt" in err and "not found" in err


@needs_shared
def test_cli_writes_dense_and_keypoints(tmp_path):
    import cv2

    img = tmp_path / "small.png"
    cv2.imwrite(str(img), cv2.resize(cv2.imread(str(R2D2_DIR / "reference" / "boat.png")), (96, 64)))
    dense, kps = tmp_path / "dense.maps", tmp_path / "kps.npz"  # written as named: no .npz added
    assert r2d2.main([str(img), "--weights", str(_weights("N16", "npz")), "--dense", str(dense),
                      "--keypoints", str(kps), "--top-k", "50", "--scale-f", "5",
                      "--min-size", "32"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dense.maps", "kps.npz", "small.png"]
    d = np.load(dense)
    assert d["descriptors"].shape == (64, 96, 128)
    assert d["reliability"].shape == d["repeatability"].shape == (64, 96)
    k = np.load(kps)
    assert tuple(k["imsize"]) == (96, 64) and k["keypoints"].shape[1] == 3
    assert len(k["scores"]) <= 50 and np.all(np.diff(k["scores"]) >= 0)
    # the keypoint descriptors are the dense map at the keypoints (single scale)
    x, y = k["keypoints"][:, 0].astype(int), k["keypoints"][:, 1].astype(int)
    np.testing.assert_allclose(k["descriptors"], d["descriptors"][y, x], atol=1e-6)
