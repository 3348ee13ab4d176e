"""The policy contract: observation fields, the served spec, instruction lookup (csp_core.contract)."""

import numpy as np
import pytest

from csp_core.contract import (
    FIELD_DTYPES,
    IMAGE_SUFFIX,
    InstructionError,
    InstructionTable,
    ObservationField,
    PolicySpec,
    Stage,
)


def test_stage_values_are_the_wire_values():
    assert (Stage.UNSPECIFIED, Stage.COARSE, Stage.FINAL) == (0, 1, 2)
    assert FIELD_DTYPES == ("float32", "uint8") and IMAGE_SUFFIX == "_image"


def test_observation_field_normalizes_and_describes_itself():
    f = ObservationField("robot0_eef_pos", [np.int64(3)])
    assert f.shape == (3,) and type(f.shape[0]) is int and f.dtype == "float32"
    assert not f.is_image and f.size == 3 and f.np_dtype == np.float32
    img = ObservationField("agentview_image", (24, 32, 3), "uint8")
    assert img.is_image and img.size == 24 * 32 * 3 and img.np_dtype == np.uint8
    assert img.to_json() == {"key": "agentview_image", "shape": [24, 32, 3], "dtype": "uint8"}
    assert ObservationField.from_json(img.to_json()) == img
    assert ObservationField.from_json(
        {"key": 5, "shape": ["2", 3.0], "dtype": "float32"}
    ) == ObservationField("5", (2, 3))
    assert ObservationField("scalar", ()).size == 1 and ObservationField("empty", (0,)).size == 0


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("", (3,)), r"^observation field key must not be empty$"),
        (("x", (3,), "float64"), r"^observation 'x': dtype 'float64' is not one of \('float32', 'uint8'\)$"),
        (("x", (2, -1)), r"^observation 'x': negative dimension in \[2, -1\]$"),
        (
            ("cam", (16, 16), "uint8"),
            r"^observation 'cam': uint8 fields are \(H, W, 3\) RGB images, got shape \[16, 16\]$",
        ),
        (("cam", (16, 16, 4), "uint8"), r"got shape \[16, 16, 4\]$"),
        (("cam", (16, 16, 3, 1), "uint8"), r"got shape \[16, 16, 3, 1\]$"),
    ],
)
def test_observation_field_refusals(args, match):
    with pytest.raises(ValueError, match=match):
        ObservationField(*args)


def test_observation_field_accepts_zero_sized_and_any_float_shape():
    ObservationField("x", (0, 3))
    ObservationField("x", (3, 4, 3, 2))  # float32 of any rank
    ObservationField("x", (8, 8, 3))  # float32 (H, W, 3) is state, not an image
    assert not ObservationField("x", (8, 8, 3)).is_image
    ObservationField("cam", (1, 1, 3), "uint8")


def spec(**kw):
    base = dict(chunk=16, control_hz=20.0, action_dim=7)
    return PolicySpec(**{**base, **kw})


def test_spec_defaults_coerce_sequences_and_derive_properties():
    s = spec(
        spectral_dims=[0, 1, 2],
        gripper_dims=[6],
        observation=[ObservationField("pos", (3,)), ObservationField("cam", (8, 8, 3), "uint8")],
        instructions=["a"],
        action_names=["x"],
    )
    assert s.spectral_dims == (0, 1, 2) and s.gripper_dims == (6,) and s.instructions == ("a",)
    assert isinstance(s.observation, tuple) and s.action_names == ("x",)
    assert s.dt == pytest.approx(0.05) and s.obs_keys == ("pos", "cam") and s.image_keys == ("cam",)
    assert [f.key for f in s.state_fields] == ["pos"] and [f.key for f in s.image_fields] == ["cam"]
    assert s.field("cam").is_image and s.dct_dims == (0, 1, 2)
    with pytest.raises(KeyError) as info:
        s.field("nope")
    assert info.value.args == ("nope",)
    d = spec()
    assert (d.split, d.spectral_dims, d.gripper_dims, d.observation, d.instructions) == (0, (), (), (), ())
    assert (d.method, d.model_version, d.coarse_available, d.max_batch, d.action_names) == (
        "",
        "",
        False,
        0,
        (),
    )
    assert spec(gripper_dims=(6,)).dct_dims == (0, 1, 2, 3, 4, 5)  # all but the gripper
    assert spec(gripper_dims=(0, 6)).dct_dims == (1, 2, 3, 4, 5)
    assert spec().dct_dims == (0, 1, 2, 3, 4, 5, 6)
    hash(spec(spectral_dims=[0]))  # frozen and hashable once the lists are tuples


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"chunk": 0}, r"^spec chunk must be >= 1, got 0$"),
        ({"control_hz": 0.0}, r"^spec control_hz must be a positive number, got 0.0$"),
        ({"control_hz": -5.0}, r"positive number, got -5.0$"),
        ({"control_hz": float("inf")}, r"positive number, got inf$"),
        ({"control_hz": float("nan")}, r"positive number, got nan$"),
        ({"action_dim": 0}, r"^spec action_dim must be >= 1, got 0$"),
        ({"split": 16}, r"^spec split 16 not in \(0, chunk=16\)$"),
        ({"split": -1}, r"^spec split -1 not in \(0, chunk=16\)$"),
        ({"spectral_dims": (0, 7)}, r"^spec dim 7 outside action_dim 7$"),
        ({"spectral_dims": (-1,)}, r"^spec dim -1 outside action_dim 7$"),
        ({"gripper_dims": (7,)}, r"^spec dim 7 outside action_dim 7$"),
        (
            {"observation": (ObservationField("a", (1,)), ObservationField("a", (2,)))},
            r"^spec observation keys repeat: \['a', 'a'\]$",
        ),
    ],
)
def test_spec_refusals(kw, match):
    with pytest.raises(ValueError, match=match):
        spec(**kw)


def test_spec_accepts_the_edges():
    assert spec(chunk=1).chunk == 1 and spec(action_dim=1).action_dim == 1
    assert spec(split=1).split == 1 and spec(split=15).split == 15 and spec(split=0).split == 0
    assert spec(spectral_dims=(0, 6), gripper_dims=(6,)).spectral_dims == (0, 6)
    assert spec(control_hz=1e-3).control_hz == 1e-3


def table(texts=("press the C key", "Press the G key."), d=4):
    return InstructionTable(list(texts), np.arange(len(texts) * d, dtype=np.float64).reshape(len(texts), d))


def test_instruction_lookup_normalizes_case_space_and_full_stop():
    t = table()
    assert t.table.dtype == np.float32 and not t.table.flags.writeable
    for text in (
        "press the C key",
        "PRESS THE C KEY",
        "  press   the c key. ",
        "press the c key\n",
        "Press the C key.",
    ):
        assert t.index(text) == 0, text
    assert t.index("press the g key") == 1 and t.index("Press the G key.") == 1
    assert InstructionTable.normalize("  Open  The\tDoor.. ") == "open the door"
    assert InstructionTable.normalize("Relax.") == "relax" and InstructionTable.normalize("Fix X") == "fix x"
    np.testing.assert_array_equal(t.embed("press the g key"), [4, 5, 6, 7])
    dup = table(("go", "GO", "stop"))
    assert dup.index("go") == 0 and dup.index("stop") == 2  # the first spelling keeps its row


def test_unknown_and_missing_instructions_are_instruction_errors():
    t = table()
    with pytest.raises(
        InstructionError,
        match=r"^unknown instruction 'fly'; this policy knows \['press the C key', 'Press the G key.'\]$",
    ) as info:
        t.index("fly")
    assert info.value.field == "instruction" and info.value.detail == str(info.value)
    assert info.value.args == (str(info.value),)  # what logging and pickling see
    long = "x" * 500
    with pytest.raises(InstructionError) as info:
        t.index(long)
    assert f"'{'x' * 200}... (500 characters)'" in str(info.value) and len(str(info.value)) < 320
    with pytest.raises(InstructionError, match=r"unknown instruction '" + "y" * 200 + "';"):
        t.index("y" * 200)  # exactly 200 characters are shown whole
    with pytest.raises(InstructionError, match=r"'" + "z" * 200 + r"\.\.\. \(201 characters\)'"):
        t.index("z" * 201)
    for missing in (None, ""):
        with pytest.raises(
            InstructionError,
            match=r"^required: this policy knows 2 \(\['press the C key', 'Press the G key.'\]\)$",
        ):
            t.index(missing)
    single = table(("do it",))
    assert single.index(None) == 0 and single.index("") == 0 and single.index("DO IT") == 0
    assert issubclass(InstructionError, ValueError)


def test_lookups_are_cached_per_raw_string_up_to_a_bound():
    t = table()
    t.index("PRESS the c key")
    assert t._cache == {"PRESS the c key": 0}
    with pytest.raises(InstructionError):
        t.index("nope")
    assert "nope" not in t._cache
    t.CACHE_SIZE = 2
    t.index("press the g key")
    t.index("Press the C key")
    assert len(t._cache) == 2 and t.index("Press the C key") == 0  # full: looked up, not stored
    assert "Press the C key" not in t._cache


def test_embed_batch_one_text_for_all_rows_or_one_per_row():
    t = table()
    np.testing.assert_array_equal(t.embed_batch("press the c key", 3), np.repeat(t.table[:1], 3, axis=0))
    np.testing.assert_array_equal(t.embed_batch(["press the g key", "press the c key"], 2), t.table[[1, 0]])
    single = table(("do it",))
    assert single.embed_batch(None, 2).shape == (2, 4)
    assert single.embed_batch([None, "do it."], 2).shape == (2, 4)
    with pytest.raises(InstructionError, match=r"^1 instructions for a batch of 2$"):
        t.embed_batch(["press the c key"], 2)
    with pytest.raises(InstructionError, match="required"):
        t.embed_batch(None, 2)


def test_table_must_have_one_row_per_instruction():
    with pytest.raises(ValueError, match=r"^expected \(2, D\) embeddings, got \(3, 4\)$"):
        InstructionTable(["a", "b"], np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"^expected \(2, D\) embeddings, got \(2,\)$"):
        InstructionTable(["a", "b"], np.zeros(2))
    t = InstructionTable(("a", "b"), np.zeros((2, 3)))
    assert t.instructions == ["a", "b"]


def test_a_repeated_instruction_is_normalized_once():
    t = table()
    calls = []

    def counting(text):
        calls.append(text)
        return InstructionTable.normalize(text)

    t.normalize = counting
    for _ in range(3):
        assert t.index("PRESS the c key") == 0
    assert calls == ["PRESS the c key"]  # robots send the same text every tick
