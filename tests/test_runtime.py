"""The one bundle runtime: instruction lookup, feeds, stages, and compute behind a backend."""

import asyncio

import numpy as np
import pytest
from support import FixtureConfig, build_bundle, sample_inputs

from csp_core.bundle import BundleError, Manifest, write_manifest
from csp_core.contract import InstructionError, ObservationField, PolicySpec
from csp_core.onnx_backend import OnnxRuntimeBackend
from csp_core.runtime import BundleRuntime, ChunkDecoder, ComputeBackend
from csp_core.spectral import idct
from csp_server.engine import EngineConfig, InferRequest, PolicyEngine


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("rt")
    build_bundle(d, FixtureConfig(images={"cam": (32, 32)}, hidden=16))
    return d


class CountingBackend(ComputeBackend):
    """A backend that wraps another and records which graphs ran: what a Triton backend sees."""

    def __init__(self, inner):
        self.inner = inner
        self.calls: list[tuple[str, int]] = []

    def roles(self):
        return self.inner.roles()

    def io(self, role):
        return self.inner.io(role)

    def info(self):
        return self.inner.info()

    def run(self, role, outputs, feeds):
        self.calls.append((role, len(feeds["lang"])))
        return self.inner.run(role, outputs, feeds)

    def close(self):
        self.inner.close()


def test_runtime_paths_agree_and_instructions_are_normalized(bundle):
    rt = BundleRuntime(bundle)
    assert rt.graph == "fused" and rt.has_stages and rt.roles == {"fused", "low", "high"}
    state, images = sample_inputs(rt.manifest, seed=3)
    obs = {**state, **images}
    fused = rt.infer(obs, "press the G key").actions
    stages = rt.infer(obs, "  Press the G KEY.", graph="stages").actions
    np.testing.assert_allclose(fused, stages, atol=1e-5)
    assert fused.shape == (16, 7)
    with pytest.raises(InstructionError, match="unknown instruction 'fly'"):
        rt(obs, "fly")
    with pytest.raises(InstructionError, match="required"):
        rt(obs, None)  # two instructions known: none cannot be guessed
    with pytest.raises(ValueError, match="missing key 'cam'"):
        rt(state, "press the G key")


def test_spec_is_the_one_contract_type(bundle):
    rt = BundleRuntime(bundle, graph="fused")
    spec = rt.spec(max_batch=4)
    assert isinstance(spec, PolicySpec) and not spec.coarse_available  # stage graphs not opened
    assert spec.image_keys == ("cam",) and spec.field("cam") == ObservationField("cam", (32, 32, 3), "uint8")
    assert BundleRuntime(bundle).spec().coarse_available
    with pytest.raises(ValueError, match=r"uint8 fields are \(H, W, 3\)"):
        ObservationField("depth", (16, 16), "uint8")


def test_fused_only_bundle_refuses_stages(tmp_path):
    build_bundle(tmp_path, FixtureConfig(graphs=("fused",), hidden=8))
    rt = BundleRuntime(tmp_path)
    assert not rt.has_stages
    with pytest.raises(BundleError, match="no low/high graph"):
        BundleRuntime(tmp_path, graph="stages")
    with pytest.raises(BundleError, match="coarse chunks need the stage graphs"):
        rt.coarse({}, None)


def test_engine_computes_only_through_its_backend(bundle):
    made = []

    def factory(root, manifest, roles):
        made.append(CountingBackend(OnnxRuntimeBackend(root, manifest, roles)))
        return made[-1]

    async def main():
        eng = PolicyEngine(bundle, EngineConfig(warmup_iters=1, max_batch=4), backend=factory)
        assert not made  # the backend opens at load, after the manifest was checked
        await eng.start()
        await eng.load_async()
        backend = made[0]
        backend.calls.clear()
        state, images = sample_inputs(eng.manifest)
        lang = eng.language.embed("press the C key")
        await eng.infer(InferRequest({**state, **images}, lang))
        plain = list(backend.calls)
        backend.calls.clear()
        req = eng.submit(InferRequest({**state, **images}, lang, want_coarse=True))
        await req.coarse
        await req.final
        coarse = list(backend.calls)
        await eng.close(2)
        return plain, coarse

    plain, coarse = asyncio.run(main())
    assert plain == [("fused", 1)] and coarse == [("low", 1), ("high", 1)]


# -- the runtime itself, over a fake compute backend (no onnxruntime): fast and exact ----------------
def tiny_bundle(root, graphs=("fused", "low", "high"), gripper=True, observation=None, normalization=None):
    """K=4, split 2, A=3 (dims 0-1 spectral, 2 the gripper unless ``gripper=False``)."""
    rng = np.random.default_rng(0)
    spectral = [0, 1] if gripper else [0, 1, 2]
    s = len(spectral)
    fields = [ObservationField("s", (2,)), ObservationField("cam", (2, 2, 3), "uint8")]
    norm = {
        "coeff_mean": rng.normal(size=(4, s)).tolist(),
        "coeff_std": rng.uniform(0.5, 2.0, size=(4, s)).tolist(),
        "gripper_mean": [0.3],
        "gripper_std": [1.7],
    }
    m = Manifest(
        method="csp", chunk=4, split=2, action_dim=3, spectral_dims=spectral, control_hz=10.0,
        observation=fields if observation is None else observation,
        normalization=norm if normalization is None else normalization,
        language={"encoder": "learned", "dim": 3, "instructions": ["a", "b"], "file": "language.npy"},
        graphs={role: f"{role}.onnx" for role in graphs},
    )  # fmt: skip
    for name in m.graphs.values():
        (root / name).write_bytes(b"")
    np.save(root / "language.npy", np.arange(6, dtype=np.float32).reshape(2, 3))
    write_manifest(root, m)
    return root


class FakeBackend(ComputeBackend):
    """Outputs that depend on the feeds, so batching, routing and decoding are all visible."""

    def __init__(self, manifest, roles, outputs=None, inputs=None):
        self.m = manifest
        self._roles = list(roles)
        feeds = [f"obs.{f.key}" for f in manifest.observation] + ["lang"]
        s = len(manifest.spectral_dims)
        default_out = {
            "fused": ["actions", "coeff_low", "coeff_high"],
            "fused_int8": ["actions"],
            "low": ["coeff_low", "gripper"] if s < manifest.action_dim else ["coeff_low"],
            "high": ["coeff_high"],
        }
        self.outputs = {**default_out, **(outputs or {})}
        self.inputs = {r: feeds + (["coeff_low"] if r == "high" else []) for r in default_out}
        self.inputs.update(inputs or {})
        self.calls = []
        self.closed = False

    def roles(self):
        return self._roles

    def io(self, role):
        return self.inputs[role], self.outputs[role]

    def run(self, role, outputs, feeds):
        self.calls.append((role, list(outputs), {k: (v.shape, v.dtype) for k, v in feeds.items()}))
        b = feeds["lang"].shape[0]
        base = feeds["lang"].sum(axis=1) + (feeds["obs.s"].sum(axis=1) if "obs.s" in feeds else 0)
        s, k, split = len(self.m.spectral_dims), self.m.chunk, self.m.split
        low = (base[:, None, None] + np.arange(split * s).reshape(1, split, s)).astype(np.float32)
        named = {
            "coeff_low": low,
            "gripper": (base[:, None, None] / 10 + 0.37 * np.arange(k)[None, :, None]).astype(np.float32),
            "coeff_high": (
                feeds["coeff_low"].sum(axis=(1, 2))[:, None, None] * np.ones((1, k - split, s))
            ).astype(np.float32)
            if "coeff_low" in feeds
            else np.ones((b, k - split, s), np.float32),
            "actions": np.full((b, k, self.m.action_dim), 7.0, np.float32) * base[:, None, None],
        }
        return [named[o] for o in outputs]

    def close(self):
        self.closed = True


def fake_runtime(root, graph=None, made=None, **kw):
    def factory(r, manifest, roles):
        backend = FakeBackend(manifest, roles, **kw)
        if made is not None:
            made.append(backend)
        return backend

    return BundleRuntime(root, graph, backend=factory)


def sub(root, name):
    (root / name).mkdir()
    return root / name


def one_obs(s=(0.5, 1.5)):
    return {"s": list(s), "cam": np.zeros((2, 2, 3), np.uint8)}


def test_stages_decode_bit_for_bit_like_the_manifest_and_unbatch(tmp_path):
    made = []
    rt = fake_runtime(tiny_bundle(tmp_path), "stages", made)
    assert rt.graph == "stages" and rt.has_stages and rt.roles == {"low", "high"} and not rt.has_fused
    out = rt.infer(one_obs(), "b")
    (backend,) = made
    assert [c[0] for c in backend.calls] == ["low", "high"]
    low_call, high_call = backend.calls
    assert low_call[1] == ["coeff_low", "gripper"] and high_call[1] == ["coeff_high"]
    assert low_call[2]["obs.s"] == ((1, 2), np.float32) and low_call[2]["obs.cam"] == ((1, 2, 2, 3), np.uint8)
    assert low_call[2]["lang"] == ((1, 3), np.float32) and high_call[2]["coeff_low"] == (
        (1, 2, 2),
        np.float32,
    )
    base = 2.0 + 3 + 4 + 5  # obs sum + language row "b"
    cl = (base + np.arange(4).reshape(1, 2, 2)).astype(np.float32)
    ch = np.full((1, 2, 2), cl.sum(), np.float32)
    g = rt.run_low(rt.feeds(one_obs(), "b")[0])[1]  # exactly what the low stage produced
    np.testing.assert_allclose(g[0, :, 0], base / 10 + 0.37 * np.arange(4), rtol=1e-6)
    np.testing.assert_array_equal(out.coeff_low, cl[0])
    np.testing.assert_array_equal(out.coeff_high, ch[0])
    decoder = ChunkDecoder(rt.manifest)  # the one decoder: the same float32 math
    np.testing.assert_array_equal(out.actions, decoder.decode(cl, ch, g)[0])
    assert out.actions.dtype == np.float32 and out.actions.shape == (4, 3)
    coarse = rt.coarse(one_obs(), "b")
    np.testing.assert_array_equal(coarse, decoder.decode(cl, None, g)[0])
    np.testing.assert_array_equal(rt(one_obs(), "b"), out.actions)
    batch = {"s": [[0.5, 1.5], [1.0, 1.0]], "cam": np.zeros((2, 2, 2, 3), np.uint8)}
    two = rt.infer(batch, ["b", "a"])
    assert two.actions.shape == (2, 4, 3) and two.coeff_low.shape == (2, 2, 2)
    np.testing.assert_array_equal(two.actions[0], out.actions)
    assert rt.coarse(batch, "a").shape == (2, 4, 3)


def test_fused_path_requests_only_the_known_outputs_of_the_chosen_graph(tmp_path):
    made = []
    root = tiny_bundle(tmp_path, graphs=("fused", "fused_int8", "low", "high"))
    outputs = {"fused": ["debug", "actions", "coeff_low", "coeff_high"]}
    rt = fake_runtime(root, None, made, outputs=outputs)
    assert rt.graph == "fused" and rt.roles == {"fused", "low", "high"} and rt.has_fused
    out = rt.infer(one_obs(), "a")
    assert made[0].calls[-1][:2] == ("fused", ["actions", "coeff_low", "coeff_high"])
    base = 2.0 + 0 + 1 + 2
    np.testing.assert_array_equal(out.actions, np.full((4, 3), 7.0 * base, np.float32))
    np.testing.assert_array_equal(out.coeff_low, base + np.arange(4).reshape(2, 2))
    np.testing.assert_array_equal(out.coeff_high, np.ones((2, 2)))
    stages = rt.infer(one_obs(), "a", graph="stages")
    assert [c[0] for c in made[0].calls[-2:]] == ["low", "high"] and stages.coeff_high.shape == (2, 2)
    int8 = fake_runtime(root, "fused_int8", made)
    assert int8.graph == "fused_int8" and int8.roles == {"fused_int8"}
    q = int8.infer(one_obs(), "a")
    assert made[-1].calls[-1][:2] == ("fused_int8", ["actions"])
    assert q.coeff_low is None and q.coeff_high is None and q.actions.shape == (4, 3)
    assert int8.infer({"s": [[0, 0]], "cam": np.zeros((1, 2, 2, 3), np.uint8)}, "a").coeff_low is None


def test_graph_choice_and_refusals(tmp_path):
    stages_only = tiny_bundle(sub(tmp_path, "s"), ("low", "high"))
    rt = fake_runtime(stages_only)
    assert rt.graph == "stages" and rt.has_stages and rt.roles == {"low", "high"}
    fused_only = tiny_bundle(sub(tmp_path, "f"), ("fused",))
    assert fake_runtime(fused_only).graph == "fused" and not fake_runtime(fused_only).has_stages
    low_only = tiny_bundle(sub(tmp_path, "l"), ("low",))
    with pytest.raises(BundleError, match="bundle has neither a fused graph nor low\\+high stages"):
        fake_runtime(low_only)
    with pytest.raises(ValueError, match=r"^graph must be fused, stages or fused_int8, got 'int8'$"):
        fake_runtime(fused_only, "int8")
    with pytest.raises(BundleError, match=r"bundle has no fused_int8 graph \(has: fused\)$"):
        fake_runtime(fused_only, "fused_int8")
    with pytest.raises(BundleError, match=r"bundle has no low/high graph \(has: fused\)$"):
        fake_runtime(fused_only, "stages")
    with pytest.raises(BundleError, match=r"bundle has no fused graph \(has: high, low\)$"):
        fake_runtime(stages_only, "fused")


def test_feeds_convert_check_and_batch(tmp_path):
    rt = fake_runtime(tiny_bundle(tmp_path), "fused")
    feeds, batched = rt.feeds(one_obs(), "b")
    assert not batched and set(feeds) == {"obs.s", "obs.cam", "lang"}
    assert feeds["obs.s"].dtype == np.float32 and feeds["obs.s"].shape == (1, 2)
    np.testing.assert_array_equal(feeds["lang"], [[3, 4, 5]])
    feeds, batched = rt.feeds({"s": np.zeros((3, 2)), "cam": np.zeros((3, 2, 2, 3))}, "a")
    assert batched is True and feeds["obs.cam"].dtype == np.uint8 and feeds["lang"].shape == (3, 3)
    with pytest.raises(ValueError, match=r"^observation 's' has shape \(3,\), bundle expects \(2,\)$"):
        rt.feeds({"s": [1.0, 2.0, 3.0], "cam": np.zeros((2, 2, 3))}, "a")
    with pytest.raises(
        ValueError, match=r"^observation 'cam' has shape \(1, 2, 2\), bundle expects \(2, 2, 3\)$"
    ):
        rt.feeds({"s": [1.0, 2.0], "cam": np.zeros((1, 2, 2))}, "a")
    with pytest.raises(ValueError, match=r"missing key 'cam' \(bundle expects: \['s', 'cam'\]\)$"):
        rt.feeds({"s": [1.0, 2.0]}, "a")
    blind = fake_runtime(tiny_bundle(sub(tmp_path, "x"), observation=[]))
    feeds, batched = blind.feeds({}, "b")
    assert feeds["lang"].shape == (1, 3) and not batched  # no observation: one row
    ex = rt.example_feeds(2)
    assert ex["obs.s"].shape == (2, 2) and ex["obs.s"].dtype == np.float32 and not ex["obs.s"].any()
    assert ex["obs.cam"].dtype == np.uint8 and ex["obs.cam"].shape == (2, 2, 2, 3)
    np.testing.assert_array_equal(ex["lang"], [[0, 1, 2], [0, 1, 2]])


def test_stack_builds_batched_feeds_from_validated_observations(tmp_path):
    rt = fake_runtime(tiny_bundle(tmp_path), "fused")
    o1 = {"s": np.array([1, 2], np.float32), "cam": np.zeros((2, 2, 3), np.uint8)}
    o2 = {"s": np.array([3, 4], np.float32), "cam": np.ones((2, 2, 3), np.uint8)}
    lang = [np.zeros(3, np.float32), np.ones(3, np.float32)]
    one = rt.stack([o1], lang[:1])
    assert (
        set(one) == {"obs.s", "obs.cam", "lang"}
        and one["obs.s"].shape == (1, 2)
        and one["lang"].shape == (1, 3)
    )
    two = rt.stack([o1, o2], lang)
    np.testing.assert_array_equal(two["obs.s"], [[1, 2], [3, 4]])
    assert two["obs.cam"].shape == (2, 2, 2, 3) and two["lang"].tolist() == [[0, 0, 0], [1, 1, 1]]
    three = rt.stack([o1, o2, o1], [*lang, lang[0]])
    assert three["obs.s"].shape == (3, 2) and three["lang"].shape == (3, 3)


def test_graph_io_is_checked_when_the_backend_opens(tmp_path):
    root = tiny_bundle(tmp_path)
    cases = [
        (
            "fused",
            {"inputs": {"fused": ["obs.cam", "lang"]}},
            r"graph 'fused' has inputs \['lang', 'obs.cam'\]",
        ),
        ("stages", {"inputs": {"high": ["obs.s", "obs.cam", "lang"]}}, r"expected \['coeff_low', 'lang'"),
        (
            "fused",
            {"outputs": {"fused": ["coeff_low"]}},
            r"outputs \['coeff_low'\]; expected .* / \['actions'\]",
        ),
        ("stages", {"outputs": {"low": ["gripper"]}}, r"graph 'low' .* / \['coeff_low'\]$"),
    ]
    for graph, kw, match in cases:
        with pytest.raises(BundleError, match=match):
            fake_runtime(root, graph, **kw)


def test_a_policy_without_gripper_dims_needs_no_gripper_output(tmp_path):
    made = []
    rt = fake_runtime(tiny_bundle(tmp_path, gripper=False), "stages", made)
    batch = {"s": [[1, 1], [2, 2], [3, 3]], "cam": np.zeros((3, 2, 2, 3))}
    coeff_low, gripper = rt.run_low(rt.feeds(batch, "a")[0])
    assert made[0].calls[-1][1] == ["coeff_low"]
    assert coeff_low.shape == (3, 2, 3) and gripper.shape == (3, 4, 0) and gripper.dtype == np.float32
    out = rt.infer(one_obs(), "a").actions
    assert out.shape == (4, 3) and np.isfinite(out).all()


def test_missing_normalization_means_identity(tmp_path):
    rt = fake_runtime(tiny_bundle(tmp_path, normalization={}), "stages")
    cl = np.arange(4, dtype=np.float32).reshape(1, 2, 2)
    ch = np.ones((1, 2, 2), np.float32)
    g = np.full((1, 4, 1), 0.5, np.float32)
    out = rt.decode(cl, ch, g)
    np.testing.assert_allclose(out[..., :2], idct(np.concatenate([cl, ch], axis=1)), atol=1e-6)
    np.testing.assert_array_equal(out[..., 2:], g)


def test_threads_reach_the_onnxruntime_backend(tmp_path, monkeypatch):
    import csp_core.onnx_backend as ob

    seen = []

    class Recorder(FakeBackend):
        def __init__(self, root, manifest, roles, intra_op_threads):
            super().__init__(manifest, roles)
            seen.append(intra_op_threads)

    monkeypatch.setattr(ob, "OnnxRuntimeBackend", Recorder)
    root = tiny_bundle(tmp_path)
    monkeypatch.delenv("CSP_ORT_THREADS", raising=False)
    BundleRuntime(root, "fused")
    BundleRuntime(root, "fused", threads=3)
    monkeypatch.setenv("CSP_ORT_THREADS", "2")
    BundleRuntime(root, "fused")
    BundleRuntime(root, "fused", threads=1)
    assert seen == [0, 3, 2, 1]


def test_lazy_open_close_and_spec(tmp_path):
    made = []
    root = tiny_bundle(tmp_path)

    def factory(r, manifest, roles):
        made.append(FakeBackend(manifest, roles))
        return made[-1]

    rt = BundleRuntime(root, lazy=True, backend=factory)
    assert rt.backend is None and rt.roles == frozenset() and not made
    with pytest.raises(RuntimeError, match=r"backend is not open yet \(call open\(\)\)"):
        rt.run_high(rt.example_feeds(1), np.zeros((1, 2, 2), np.float32))
    rt.open()
    rt.open()  # once only
    assert len(made) == 1 and rt.roles == {"fused", "low", "high"}
    spec = rt.spec()
    assert spec.max_batch == 0 and spec.coarse_available and spec.chunk == 4 and rt.spec(6).max_batch == 6
    assert rt.chunk == 4 and rt.action_dim == 3
    rt.close()
    assert made[0].closed and rt.backend is None
    rt.close()  # twice is fine
    assert not fake_runtime(root, "fused").spec().coarse_available


def test_backend_extra_roles_are_fine_but_short_answers_are_errors(tmp_path):
    root = tiny_bundle(tmp_path)

    class Extra(FakeBackend):
        def roles(self):
            return [*self._roles, "low_int8"]  # e.g. a Triton repository with more models

        def io(self, role):
            return (super().io("low")[0], ["x"]) if role == "low_int8" else super().io(role)

    rt = BundleRuntime(root, "fused", backend=lambda r, m, roles: Extra(m, roles))
    assert rt.roles == {"fused", "low_int8"}

    class Short(FakeBackend):
        def run(self, role, outputs, feeds):
            return super().run(role, outputs, feeds)[:1]  # asked for three, answers one

    rt = BundleRuntime(root, "fused", backend=lambda r, m, roles: Short(m, roles))
    with pytest.raises(ValueError, match="zip"):
        rt.infer(one_obs(), "a")


def test_a_runtime_that_is_not_open_says_so(bundle):
    rt = BundleRuntime(bundle, lazy=True)
    feeds = rt.example_feeds(1)
    for call in (lambda: rt.run_fused(feeds), lambda: rt.run_low(feeds)):
        with pytest.raises(RuntimeError, match="not open yet"):
            call()


def test_a_bad_language_table_is_a_bundle_error(tmp_path):
    build_bundle(tmp_path, FixtureConfig(hidden=8))
    (tmp_path / "language.npy").write_bytes(b"not numpy at all")
    with pytest.raises(BundleError, match="not a readable language table"):
        BundleRuntime(tmp_path)
    np.save(tmp_path / "language.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(BundleError, match=r"language\.npy"):  # pickled objects are never loaded
        BundleRuntime(tmp_path)
