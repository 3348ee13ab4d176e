"""The wire codec (csp_protos.codec) and the generated code: round trips, refusals, freshness."""

import re
from pathlib import Path

import numpy as np
import pytest

from csp_core.contract import ObservationField, PolicySpec, Stage
from csp_protos import _generate
from csp_protos.codec import (
    CodecError,
    Limits,
    ObservationSchema,
    decode_chunk,
    decode_image,
    encode_image,
    from_tensor,
    image_header_size,
    make_observation,
    pb,
    spec_from_proto,
    spec_to_proto,
    to_tensor,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "dtype", ["float32", "float64", "float16", "uint8", "int8", "int32", "int64", "bool"]
)
def test_tensor_round_trip_every_dtype(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    msg = pb.Tensor.FromString(to_tensor(a).SerializeToString())
    back = from_tensor(msg)
    assert back.dtype == a.dtype and back.shape == a.shape and np.array_equal(back, a)
    assert not back.flags.writeable  # a view of the message bytes, no copy


def test_tensor_big_endian_and_strided_inputs_are_normalised():
    a = np.arange(12, dtype=">f4").reshape(3, 4)[:, ::2]
    back = from_tensor(to_tensor(a))
    assert back.dtype == np.dtype("<f4") and np.array_equal(back, a)


def test_tensor_refusals_name_the_field():
    t = to_tensor(np.zeros((2, 3), np.float32))
    t.data = t.data[:-1]
    with pytest.raises(CodecError, match=r"state\.x: has 23 bytes but shape \[2, 3\] of float32 needs 24"):
        from_tensor(t, "state.x")
    with pytest.raises(CodecError, match="unknown or unspecified dtype"):
        from_tensor(pb.Tensor(shape=[1], data=b"\0"), "f")
    with pytest.raises(CodecError, match="negative dimension"):
        from_tensor(pb.Tensor(dtype=pb.UINT8, shape=[-1], data=b""), "f")
    with pytest.raises(CodecError, match="exceeds the limit"):
        from_tensor(to_tensor(np.zeros(100, np.float32)), "f", Limits(max_tensor_bytes=64))


def test_images_round_trip_and_headers():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, size=(24, 40, 3), dtype=np.uint8)
    for enc in ("png", "raw"):
        msg = encode_image(img, enc)
        assert np.array_equal(decode_image(msg, expected_shape=(24, 40, 3)), img)  # lossless, RGB kept
    jpg = encode_image(np.full((24, 40, 3), (200, 30, 10), np.uint8), "jpeg", quality=95)
    assert image_header_size(jpg.data, pb.Image.JPEG) == (24, 40)
    out = decode_image(jpg)
    assert np.abs(out.astype(int) - (200, 30, 10)).max() < 8  # channel order is RGB, not BGR
    assert image_header_size(encode_image(img, "png").data, pb.Image.PNG) == (24, 40)


def test_image_refusals():
    img = np.zeros((16, 16, 3), np.uint8)
    with pytest.raises(CodecError, match=r"images\.cam: image is 16x16, expected 32x32"):
        decode_image(encode_image(img, "png"), "images.cam", (32, 32, 3))
    with pytest.raises(CodecError, match="not a decodable JPEG"):
        decode_image(pb.Image(encoding=pb.Image.JPEG, data=b"\xff\xd8garbage"), "images.cam")
    with pytest.raises(CodecError, match="not a decodable PNG"):
        decode_image(pb.Image(encoding=pb.Image.PNG, data=b"nope"), "images.cam")
    with pytest.raises(CodecError, match="encoded bytes exceeds"):
        decode_image(encode_image(img, "png"), "images.cam", limits=Limits(max_image_bytes=10))
    # A tiny PNG that claims to be huge is refused from its header, before any pixel is decoded.
    bomb = bytearray(encode_image(img, "png").data)
    bomb[16:24] = (100_000).to_bytes(4, "big") * 2
    with pytest.raises(CodecError, match="exceeds the limit of"):
        decode_image(pb.Image(encoding=pb.Image.PNG, data=bytes(bomb)), "images.cam")
    with pytest.raises(CodecError, match="raw image has 10 bytes"):
        decode_image(
            pb.Image(encoding=pb.Image.RAW, data=b"0" * 10, height=2, width=2, channels=3), "images.cam"
        )
    with pytest.raises(CodecError, match="RAW, JPEG or PNG"):
        decode_image(pb.Image(data=b"x"), "images.cam")


SCHEMA = ObservationSchema(
    [
        ObservationField("pos", (3,), "float32"),
        ObservationField("cam", (8, 8, 3), "uint8"),
    ]
)


def good_obs(**kw):
    return make_observation(
        {"pos": np.ones(3, np.float32)}, {"cam": np.zeros((8, 8, 3), np.uint8)}, image_encoding="png", **kw
    )


def test_observation_schema_decode_and_refusals():
    out = SCHEMA.decode(pb.Observation.FromString(good_obs(tick=5).SerializeToString()))
    assert out["pos"].tolist() == [1, 1, 1] and out["cam"].shape == (8, 8, 3)
    cases = {
        r"state\.pos: dtype float64, expected float32": lambda m: to_tensor(np.ones(3), m.state["pos"]),
        r"state\.pos: shape \[4\], expected \[3\]": lambda m: to_tensor(
            np.ones(4, np.float32), m.state["pos"]
        ),
        r"state\.pos: contains NaN or inf": lambda m: to_tensor(
            np.array([0, np.nan, 0], np.float32), m.state["pos"]
        ),
        r"state\.extra: unknown key": lambda m: to_tensor(np.ones(1, np.float32), m.state["extra"]),
        r"state\.pos: missing": lambda m: m.state.pop("pos"),
        r"images\.cam: missing": lambda m: m.images.pop("cam"),
    }
    for pattern, mutate in cases.items():
        m = good_obs()
        mutate(m)
        with pytest.raises(CodecError, match=pattern) as info:
            SCHEMA.decode(m)
        assert info.value.code == "INVALID_ARGUMENT"


def test_check_mapping_casts_numbers_but_not_objects():
    out = SCHEMA.check_mapping({"pos": [1.0, 2.0, 3.0], "cam": np.zeros((8, 8, 3), np.uint8)})
    assert out["pos"].dtype == np.float32
    with pytest.raises(CodecError, match=r"obs\.cam: dtype float64, expected uint8"):
        SCHEMA.check_mapping({"pos": np.ones(3), "cam": np.zeros((8, 8, 3))})
    with pytest.raises(CodecError, match=r"obs\.pos: dtype object"):
        SCHEMA.check_mapping(
            {"pos": np.array([None, 1, 2], dtype=object), "cam": np.zeros((8, 8, 3), np.uint8)}
        )


def test_decode_chunk():
    msg = pb.ActionChunk(start_tick=7, stage=pb.COARSE, model_version="v")
    to_tensor(np.ones((4, 2), np.float32), msg.actions)
    to_tensor(np.ones((1, 1), np.float32), msg.coeff_low)
    d = decode_chunk(pb.ActionChunk.FromString(msg.SerializeToString()))
    assert d.start_tick == 7 and d.stage is Stage.COARSE and d.actions.shape == (4, 2)
    assert d.coeff_low is not None and d.coeff_high is None
    for bad, pattern in [
        (np.ones(4, np.float32), r"actions: expected a \(K, A\) float tensor"),
        (np.array([[0.0, np.inf]], np.float32), "actions: contains NaN or inf"),
    ]:
        to_tensor(bad, msg.actions)
        with pytest.raises(CodecError, match=pattern):
            decode_chunk(msg)


def test_policy_spec_round_trip_and_contradictions():
    spec = PolicySpec(
        chunk=16,
        control_hz=20.0,
        action_dim=7,
        split=4,
        spectral_dims=tuple(range(6)),
        gripper_dims=(6,),
        observation=(ObservationField("pos", (3,)), ObservationField("cam", (8, 8, 3), "uint8")),
        instructions=("press the C key",),
        method="csp",
        coarse_available=True,
        max_batch=8,
        action_names=("vx",),
    )
    assert spec_from_proto(pb.PolicySpec.FromString(spec_to_proto(spec).SerializeToString())) == spec
    msg = spec_to_proto(spec)
    msg.observation[1].is_image = False  # a uint8 (H, W, 3) field is an image: one rule
    with pytest.raises(CodecError, match=r"spec\.observation\[1\]: is_image=False contradicts"):
        spec_from_proto(msg)
    msg = spec_to_proto(spec)
    msg.observation[0].dtype = pb.UINT8  # uint8 must be (H, W, 3)
    with pytest.raises(CodecError, match=r"uint8 fields are \(H, W, 3\) RGB images"):
        spec_from_proto(msg)
    msg = spec_to_proto(spec)
    msg.split = 16
    with pytest.raises(CodecError, match="split 16 not in"):
        spec_from_proto(msg)


def test_wire_names_stay_csp_v1_and_generated_code_is_current(tmp_path):
    assert pb.DESCRIPTOR.package == "csp.v1"
    assert pb.DESCRIPTOR.services_by_name["PolicyService"].full_name == "csp.v1.PolicyService"
    written = _generate.generate(out_dir=tmp_path)
    assert {p.name for p in written} == {"policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py"}
    for p in written:  # the installed generated code is what the .proto says today
        assert (_generate.OUT_PACKAGE / p.name).read_text() == p.read_text(), f"{p.name} is stale: reinstall"


def test_no_pickle_and_no_top_level_csp_package():
    sources = [*ROOT.glob("protos/csp_protos/*.py"), *ROOT.glob("server/csp_server/*.py")]
    assert sources
    for path in sources:
        text = path.read_text()
        assert not re.search(r"^\s*(import|from)\s+(pickle|cPickle|dill|cloudpickle)\b", text, re.M), path
        assert "allow_pickle=True" not in text, path
    assert not (ROOT / "protos" / "csp" / "__init__.py").exists()
