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


def raw_tensor(dtype, shape, nbytes):
    return pb.Tensor(dtype=dtype, shape=shape, data=b"\0" * nbytes)


def test_tensor_size_checks_are_exact_at_their_limits():
    lim = Limits(max_tensor_bytes=64)
    assert from_tensor(raw_tensor(pb.UINT8, [64], 64), "f", lim).shape == (64,)  # at the limit: fine
    assert from_tensor(raw_tensor(pb.FLOAT32, [4, 4], 64), "f", lim).shape == (4, 4)
    with pytest.raises(CodecError, match=r"^f: 68 bytes exceeds the limit of 64$"):
        from_tensor(raw_tensor(pb.FLOAT32, [17], 68), "f", lim)
    with pytest.raises(CodecError, match=r"^f: a dimension of shape \[65\] exceeds the limit of 64 bytes$"):
        from_tensor(raw_tensor(pb.UINT8, [65], 65), "f", lim)
    with pytest.raises(CodecError, match=r"^f: a dimension of shape \[0, 4611686018427387904\] exceeds"):
        from_tensor(raw_tensor(pb.UINT8, [0, 2**62], 0), "f", lim)  # no bytes, but no such array
    assert from_tensor(raw_tensor(pb.FLOAT32, [0, 3], 0), "f").shape == (0, 3)  # empty is fine
    assert from_tensor(raw_tensor(pb.FLOAT32, [], 4), "f").shape == ()  # a scalar
    ok = from_tensor(raw_tensor(pb.UINT8, [1] * 8, 1), "f")
    assert ok.ndim == 8
    with pytest.raises(CodecError, match=r"a dimension of shape \[1, 1, 1, 1, 1, 1, 1, 65\] exceeds"):
        from_tensor(raw_tensor(pb.UINT8, [1] * 7 + [65], 65), "f", lim)  # 8 dims: shown in full
    with pytest.raises(CodecError, match=r"^f: 9 dimensions exceeds the limit of 8$"):
        from_tensor(raw_tensor(pb.UINT8, [1] * 9, 1), "f")
    with pytest.raises(CodecError, match=r"^f: negative dimension in shape \[2, -3\]$"):
        from_tensor(raw_tensor(pb.UINT8, [2, -3], 0), "f")


def test_a_tensor_with_extra_or_missing_bytes_is_refused_either_way():
    t = to_tensor(np.zeros((2, 3), np.float32))
    for data in (t.data + b"\0", t.data[:-4], b""):
        bad = pb.Tensor(dtype=t.dtype, shape=t.shape, data=data)
        with pytest.raises(
            CodecError, match=rf"^x: has {len(data)} bytes but shape \[2, 3\] of float32 needs 24$"
        ):
            from_tensor(bad, "x")
    assert from_tensor(t, "x").shape == (2, 3)
    with pytest.raises(CodecError, match=r"^tensor: unknown or unspecified dtype 99$"):
        from_tensor(pb.Tensor(dtype=99, shape=[1], data=b"\0"))


def test_schema_splits_state_and_image_keys_in_field_order():
    s = ObservationSchema(
        [
            ObservationField("b", (1,)),
            ObservationField("cam", (8, 8, 3), "uint8"),
            ObservationField("a", (2,)),
        ]
    )
    assert s.state_keys == ["b", "a"] and s.image_keys == ["cam"] and list(s.fields) == ["b", "cam", "a"]
    m = make_observation(
        {"a": np.ones(2, np.float32), "b": np.zeros(1, np.float32)},
        {"cam": np.zeros((8, 8, 3), np.uint8)},
        image_encoding="png",
    )
    out = s.decode(m)  # a schema built here, not at import time, decodes too
    assert out["a"].tolist() == [1, 1] and out["b"].dtype == np.float32 and out["cam"].shape == (8, 8, 3)


def test_schema_key_errors_name_one_key_shortly():
    m = good_obs()
    to_tensor(np.ones(1, np.float32), m.state["zz"])
    to_tensor(np.ones(1, np.float32), m.state["aa"])
    with pytest.raises(
        CodecError, match=r"^state\.aa: unknown key \(expected state keys \['pos'\]\)$"
    ) as info:
        SCHEMA.decode(m)
    assert info.value.field == "state.aa"
    m = good_obs()
    to_tensor(np.ones(1, np.float32), m.state["k" * 100])
    with pytest.raises(CodecError) as info:
        SCHEMA.decode(m)
    assert info.value.field == "state." + "k" * 80 + "..."
    m = good_obs()
    to_tensor(np.ones(1, np.float32), m.state["k" * 80])
    with pytest.raises(CodecError) as info:
        SCHEMA.decode(m)
    assert info.value.field == "state." + "k" * 80  # 80 characters are shown whole
    m = good_obs()
    to_tensor(np.ones(1, np.float32), m.state["k" * 81])
    with pytest.raises(CodecError) as info:
        SCHEMA.decode(m)
    assert info.value.field == "state." + "k" * 80 + "..."
    two = ObservationSchema([ObservationField("p", (1,)), ObservationField("q", (1,))])
    with pytest.raises(CodecError, match=r"^state\.p: missing$"):
        two.decode(make_observation({}))
    with pytest.raises(CodecError, match=r"^state\.q: missing$"):
        two.decode(make_observation({"p": np.ones(1, np.float32)}))
    with pytest.raises(CodecError, match=r"^images\.x: unknown key \(expected images keys \['cam'\]\)$"):
        SCHEMA.decode(_with_image(good_obs(), "x"))


def _with_image(m, key):
    m.images[key].CopyFrom(encode_image(np.zeros((8, 8, 3), np.uint8), "png"))
    return m


def test_schema_decode_uses_the_limits_and_checks_images():
    with pytest.raises(CodecError, match=r"^state\.pos: 12 bytes exceeds the limit of 8$"):
        SCHEMA.decode(good_obs(), Limits(max_tensor_bytes=8))
    m = good_obs()
    m.images["cam"].CopyFrom(encode_image(np.zeros((8, 8, 3), np.uint8), "raw"))
    out = SCHEMA.decode(m)
    assert out["cam"].dtype == np.uint8 and out["cam"].shape == (8, 8, 3)
    m.images["cam"].CopyFrom(encode_image(np.zeros((4, 8, 3), np.uint8), "png"))
    with pytest.raises(CodecError, match=r"^images\.cam: image is 4x8, expected 8x8") as info:
        SCHEMA.decode(m)  # refused from the header, before decoding
    assert info.value.field == "images.cam"
    with pytest.raises(CodecError, match=r"^images\.cam: .*encoded bytes exceeds"):
        SCHEMA.decode(good_obs(), Limits(max_image_bytes=16))


def test_check_array_casts_only_when_asked_and_only_real_numbers():
    assert SCHEMA.check_array("pos", np.ones(3, np.float32), "f").dtype == np.float32
    with pytest.raises(CodecError, match=r"^f: dtype float64, expected float32$"):
        SCHEMA.check_array("pos", np.ones(3), "f")
    for arr in (np.ones(3), np.ones(3, np.int64), np.ones(3, bool), np.ones(3, np.uint16)):
        out = SCHEMA.check_array("pos", arr, "f", cast=True)
        assert out.dtype == np.float32 and out.tolist() == [1, 1, 1]
    assert SCHEMA.check_array("cam", np.ones((8, 8, 3), np.int64), "f", cast=True).dtype == np.uint8
    for arr, name in ((np.ones((8, 8, 3)), "float64"), (np.ones((8, 8, 3), np.complex64), "complex64")):
        with pytest.raises(CodecError, match=rf"^f: dtype {name}, expected uint8$"):
            SCHEMA.check_array("cam", arr, "f", cast=True)  # no silent rounding of float pixels
    with pytest.raises(CodecError, match=r"^f: dtype complex128, expected float32$"):
        SCHEMA.check_array("pos", np.ones(3, complex), "f", cast=True)
    with pytest.raises(CodecError, match=r"^f: shape \[1, 3\], expected \[3\]$"):
        SCHEMA.check_array("pos", np.ones((1, 3)), "f", cast=True)
    for bad in (np.inf, -np.inf, np.nan):
        with pytest.raises(CodecError, match=r"^f: contains NaN or inf$"):
            SCHEMA.check_array("pos", np.array([0, bad, 0]), "f", cast=True)
    big = np.array([0, 1e39, 0])  # finite in float64, inf once cast: refused after the cast
    with np.errstate(over="ignore"), pytest.raises(CodecError, match="contains NaN or inf"):
        SCHEMA.check_array("pos", big, "f", cast=True)


def test_check_mapping_names_keys_and_refuses_non_text_keys_and_ragged_values():
    good = {"pos": [1.0, 2.0, 3.0], "cam": np.zeros((8, 8, 3), np.uint8)}
    assert set(SCHEMA.check_mapping(good)) == {"pos", "cam"}
    with pytest.raises(CodecError, match=r"^obs: keys must be strings, got bytes b'pos'$"):
        SCHEMA.check_mapping({**good, b"pos": [1.0]})
    with pytest.raises(CodecError) as info:
        SCHEMA.check_mapping({**good, b"k" * 200: 1})
    assert str(info.value).endswith("...") and len(str(info.value)) < 140
    with pytest.raises(CodecError, match=r"^obs\.cam: missing$"):
        SCHEMA.check_mapping({"pos": [1.0, 2.0, 3.0]})
    with pytest.raises(CodecError, match=r"^obs\.x: unknown key \(expected obs keys \['pos', 'cam'\]\)$"):
        SCHEMA.check_mapping({**good, "x": 1})
    with pytest.raises(
        CodecError, match=r"^obs\.pos: not a rectangular array \(ValueError\('setting an array"
    ):
        SCHEMA.check_mapping({**good, "pos": [[1.0], [2.0, 3.0]]})
    with pytest.raises(CodecError, match=r"^obs\.pos: dtype float64, expected float32$"):
        SCHEMA.check_mapping({**good, "pos": np.ones(3)}, cast=False)


def test_decode_chunk_keeps_every_field_and_refuses_bad_actions():
    msg = pb.ActionChunk(
        start_tick=3, stage=pb.FINAL, model_version="m", session_id="s", request_id=11,
        timings=pb.Timings(queue_ms=1.5, infer_ms=2.5, total_ms=4.0, batch_size=3),
    )  # fmt: skip
    to_tensor(np.arange(8, dtype=np.float32).reshape(4, 2), msg.actions)
    to_tensor(np.ones((2, 2), np.float32), msg.coeff_high)
    d = decode_chunk(msg)
    assert (d.start_tick, d.stage, d.model_version, d.session_id, d.request_id) == (
        3,
        Stage.FINAL,
        "m",
        "s",
        11,
    )
    assert (d.timings.queue_ms, d.timings.infer_ms, d.timings.total_ms, d.timings.batch_size) == (
        1.5,
        2.5,
        4.0,
        3,
    )
    assert d.actions.tolist()[3] == [6, 7] and d.coeff_low is None and d.coeff_high.shape == (2, 2)
    msg.stage = 9  # a stage this build does not know
    assert decode_chunk(msg).stage is Stage.UNSPECIFIED
    for bad, pattern in [
        (np.ones((4, 2), np.int32), r"^actions: expected a \(K, A\) float tensor, got \[4, 2\] int32$"),
        (
            np.ones((1, 4, 2), np.float32),
            r"^actions: expected a \(K, A\) float tensor, got \[1, 4, 2\] float32$",
        ),
        (np.array([[np.nan, 0.0]]), r"^actions: contains NaN or inf$"),
    ]:
        to_tensor(bad, msg.actions)
        with pytest.raises(CodecError, match=pattern):
            decode_chunk(msg)
    to_tensor(np.ones((4, 2), np.float64), msg.actions)
    assert decode_chunk(msg).actions.dtype == np.float64
    with pytest.raises(CodecError, match=r"^actions: 64 bytes exceeds the limit of 16$"):
        decode_chunk(msg, Limits(max_tensor_bytes=16))
    to_tensor(np.ones((2, 2), np.float32), msg.actions)
    to_tensor(np.ones((4, 2), np.float32), msg.coeff_low)
    with pytest.raises(CodecError, match=r"^coeff_low: 32 bytes exceeds the limit of 31$"):
        decode_chunk(msg, Limits(max_tensor_bytes=31))
    to_tensor(np.ones((1, 2), np.float32), msg.coeff_low)
    to_tensor(np.ones((8, 2), np.float32), msg.coeff_high)
    with pytest.raises(CodecError, match=r"^coeff_high: 64 bytes exceeds the limit of 32$"):
        decode_chunk(msg, Limits(max_tensor_bytes=32))
    msg.coeff_low.data = b"\0"
    with pytest.raises(CodecError, match=r"^coeff_low: has 1 bytes"):
        decode_chunk(msg)
    to_tensor(np.ones((1, 2), np.float32), msg.coeff_low)
    msg.coeff_high.data = b"\0"
    with pytest.raises(CodecError, match=r"^coeff_high: has 1 bytes"):
        decode_chunk(msg)


def test_spec_from_proto_names_the_part_that_breaks_the_contract():
    spec = PolicySpec(
        chunk=8, control_hz=10.0, action_dim=3, observation=(ObservationField("p", (2,)),), model_version="v3"
    )
    msg = spec_to_proto(spec)
    assert spec_from_proto(msg) == spec and spec_from_proto(msg).model_version == "v3"
    msg.observation[0].dtype = 0
    with pytest.raises(CodecError, match=r"^spec\.observation\[0\]: unknown or unspecified dtype 0$") as info:
        spec_from_proto(msg)
    assert info.value.field == "spec.observation[0]"
    msg = spec_to_proto(spec)
    msg.observation[0].dtype = pb.FLOAT64
    with pytest.raises(
        CodecError, match=r"^spec\.observation\[0\]: observation 'p': dtype 'float64' is not one of"
    ):
        spec_from_proto(msg)
    msg = spec_to_proto(spec)
    msg.observation[0].is_image = True
    with pytest.raises(CodecError, match=r"is_image=True contradicts dtype float32 of 'p'$"):
        spec_from_proto(msg)
    msg = spec_to_proto(spec)
    msg.control_hz = 0.0
    with pytest.raises(CodecError, match=r"^spec: spec control_hz must be a positive number") as info:
        spec_from_proto(msg)
    assert info.value.field == "spec" and info.value.code == "INVALID_ARGUMENT"
    msg = spec_to_proto(spec)
    msg.observation.add().CopyFrom(msg.observation[0])
    with pytest.raises(CodecError, match=r"^spec: spec observation keys repeat"):
        spec_from_proto(msg)
