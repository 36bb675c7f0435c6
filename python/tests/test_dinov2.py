"""d3fields.Dinov2 from Python: the committed small models (made from the authors' code by
scripts/make_dinov2_test_data.py) give the authors' maps, batched and framed alike; a missing or
foreign file is an InputError naming the conversion; the authors' .pth converts (where PyTorch is
installed: it is not part of the test install)."""

import os

import numpy as np
import pytest

import d3fields
from d3fields.tools.convert import ConvertError, dinov2_metadata
from helpers import ROOT, SCENE

DATA = ROOT / "tests" / "data" / "dinov2"
TOLERANCE = 1e-4  # as tests/dinov2.rs: measured ≤ 5e-6 against PyTorch


def test_maps_equal_the_authors_and_batches_equal_single_images():
    m = d3fields.Dinov2(str(DATA / "plain_d12_w48.safetensors"))
    assert m.config["width"] == 48 and m.config["depth"] == 12 and m.config["registers"] == 0
    img = np.load(DATA / "image_random.npy")
    got = m.features(img, bgr=True)
    want = np.load(DATA / "out_plain_d12_w48_random_bgr.npy")
    assert got.shape == want.shape == (24, 32, 48)
    assert np.abs(got - want).max() < TOLERANCE
    flipped = np.ascontiguousarray(img[:, ::-1])
    batch, t = m.features_batch([img, flipped], bgr=True, timings=True)
    assert set(t) == {"embed", "attention", "mlp", "norm"}
    np.testing.assert_allclose(batch[0], got, atol=1e-5)
    np.testing.assert_allclose(batch[1], m.features(flipped, bgr=True), atol=1e-5)


def test_a_frame_gets_descriptor_maps_from_its_colour():
    scene = d3fields.Scene.load(SCENE)
    frame = scene.frame(0)
    assert frame.feature_channels == 128  # the recording's stand-in maps
    model = d3fields.Dinov2(str(DATA / "reg_d2_w96.safetensors"))
    seen = model.frame(frame, bgr=True)
    assert seen.feature_channels == 96 and seen.views == frame.views
    # View 0's map is the model's map of camera 0's colour image.
    want = np.load(DATA / "out_reg_d2_w96_scene_bgr.npy")
    # Maps span the image corner to corner (SPEC: align-corners sampling), so the corner pixels
    # read the corner cells alone.
    assert np.abs(seen.pixel_descriptor(0, 0.0, 0.0) - want[0, 0]).max() < TOLERANCE
    assert np.abs(seen.pixel_descriptor(0, 639.0, 359.0) - want[-1, -1]).max() < TOLERANCE
    field = d3fields.Engine("cpu").fuse(seen, mu=scene.mu)
    out = field.query(np.array([[0.0, 0.0, 0.02]], np.float32), outputs=["features"])
    assert out["features"].shape == (1, 96)
    # A field whose maps the model computes at upload samples them as the frame's are sampled.
    computed = d3fields.Engine("cpu").fuse(frame, mu=scene.mu, features=model, bgr=True)
    for u, v in [(0.0, 0.0), (639.0, 359.0), (123.25, 77.5)]:
        np.testing.assert_array_equal(computed.pixel_descriptor(0, u, v), seen.pixel_descriptor(0, u, v))
    with pytest.raises(d3fields.InputError, match="view"):
        computed.pixel_descriptor(9, 0.0, 0.0)


def test_missing_and_foreign_files_are_input_errors(tmp_path):
    with pytest.raises(d3fields.InputError, match="convert-dinov2"):
        d3fields.Dinov2(str(tmp_path / "dinov2_vitl14.safetensors"))
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}      ")
    with pytest.raises(d3fields.InputError, match="neither a DINOv2 checkpoint"):
        d3fields.Dinov2(str(bad))
    with pytest.raises(d3fields.InputError, match="unknown model"):
        d3fields.Dinov2.random("vit_huge")
    assert d3fields.Dinov2.random("vits14_reg").config["registers"] == 4
    with pytest.raises(d3fields.InputError, match="at least 10"):
        d3fields.Dinov2(str(DATA / "plain_d12_w48.safetensors")).features(np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(ConvertError, match="no released model"):
        dinov2_metadata({"cls_token": np.zeros((1, 1, 50)), "pos_embed": np.zeros((1, 1370, 50))})


def test_the_authors_checkpoint_converts(tmp_path):
    torch = pytest.importorskip("torch", reason="PyTorch reads the authors' .pth; it is not in the test install")
    from d3fields.tools.__main__ import main

    m = d3fields.Dinov2(str(DATA / "reg_d2_w96.safetensors"))
    # The authors' state dict as their .pth holds it, rebuilt from the committed weights.
    import json
    import struct

    raw = (DATA / "reg_d2_w96.safetensors").read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    sd = {}
    for k, v in header.items():
        if k != "__metadata__":
            a, b = v["data_offsets"]
            sd[k] = torch.from_numpy(np.frombuffer(raw[8 + n + a:8 + n + b], "<f4").reshape(v["shape"]).copy())
    torch.save(sd, tmp_path / "dinov2_vits14_reg4_pretrain.pth")
    with pytest.raises(SystemExit):
        main(["convert-dinov2"])
    assert main(["convert-dinov2", str(tmp_path / "dinov2_vits14_reg4_pretrain.pth"), str(tmp_path / "m.safetensors"),
                 "--heads", "2"]) == 0
    img = np.load(DATA / "image_random.npy")
    np.testing.assert_array_equal(d3fields.Dinov2(str(tmp_path / "m.safetensors")).features(img), m.features(img))
    assert main(["convert-dinov2", str(tmp_path / "missing.pth"), str(tmp_path / "n.safetensors")]) == 2


def small_colour_frame(rng, views=2, w=120, h=80):
    """Cameras 0.8 m above a plane, looking down, with random colour and one instance."""
    out = []
    for _ in range(views):
        world_to_camera = np.diag([1.0, -1.0, -1.0, 1.0])
        world_to_camera[:2, 3] = rng.uniform(-0.05, 0.05, 2)
        world_to_camera[2, 3] = 0.8
        m = np.zeros((h, w), np.uint8)
        m[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4] = 1
        out.append({
            "depth": np.full((h, w), 0.8, np.float32),
            "K": [w * 0.9, w * 0.9, (w - 1) / 2, (h - 1) / 2],
            "world_to_camera": world_to_camera,
            "color": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "masks": m,
            "instances": [{"id": 1, "label": "box", "confidence": 1.0}],
        })
    return out


def engines():
    """The CPU engine and the GPU one (any adapter; required when D3F_REQUIRE_GPU=1)."""
    out = [d3fields.Engine("cpu")]
    try:
        out.append(d3fields.Engine("gpu"))
    except d3fields.DeviceError:
        if os.environ.get("D3F_REQUIRE_GPU") == "1":
            raise
    return out


def test_the_engine_computes_maps_and_fuses_them_without_host_maps():
    rng = np.random.default_rng(7)
    model = d3fields.Dinov2(str(DATA / "reg_d2_w96.safetensors"))
    views = small_colour_frame(rng)
    plain = d3fields.Frame.from_arrays(views)
    assert plain.feature_channels is None
    host = d3fields.Frame.from_arrays(views, features=model)
    assert host.feature_channels == 96
    points = np.array([[x, y, 0.0] for x in (-0.05, 0.0, 0.04) for y in (-0.03, 0.0, 0.02)], np.float32)
    img = views[0]["color"]
    for engine in engines():
        # Engine.features: the model on this engine (on a GPU the maps are read back).
        (fmap,) = engine.features([img], model)
        assert fmap.shape == (8, 12, 96)
        np.testing.assert_allclose(fmap, model.features(img), atol=TOLERANCE)
        want = engine.fuse(host).query(points, outputs=["features"])["features"]
        # Engine.fuse(features=model): the maps computed on the engine (never on the host).
        got = engine.fuse(plain, features=model).query(points, outputs=["features"])["features"]
        assert got.shape == (9, 96)
        np.testing.assert_allclose(got, want, atol=2 * TOLERANCE)
        projection = rng.normal(size=(4, 96)).astype(np.float32)
        got = engine.fuse(plain, features=model, projection=projection).query(points, outputs=["features"])
        np.testing.assert_allclose(got["features"], want @ projection.T, atol=1e-3)
        with pytest.raises(d3fields.InputError, match="no colour image"):
            engine.fuse(d3fields.Frame.from_arrays([{k: v for k, v in views[0].items() if k != "color"}]),
                        features=model)


def test_a_model_at_float16_precision_gives_nearly_the_float32_maps_on_every_engine():
    rng = np.random.default_rng(8)
    model = d3fields.Dinov2(str(DATA / "reg_d2_w96.safetensors"))
    assert model.precision == "f32"
    half = model.with_precision("f16")
    assert half.precision == "f16" and model.precision == "f32"
    img = small_colour_frame(rng)[0]["color"]
    for engine in engines():
        (full,) = engine.features([img], model)
        (got,) = engine.features([img], half)
        # tests/parity_vit.rs: float16 weights and activations against float32, within 1e-2.
        d = np.abs(got - full).max()
        assert 0.0 < d < 1e-2, d
        assert d3fields.Dinov2.random("vits14", precision="f16_weights").precision == "f16_weights"
    with pytest.raises(d3fields.InputError, match="'f8'.*'f16'"):
        d3fields.Dinov2(str(DATA / "reg_d2_w96.safetensors"), precision="f8")
