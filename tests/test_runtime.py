"""The one bundle runtime: instruction lookup, feeds, stages, and compute behind a backend."""

import asyncio

import numpy as np
import pytest
from support import FixtureConfig, build_bundle, sample_inputs

from csp_core.bundle import BundleError
from csp_core.contract import InstructionError, ObservationField, PolicySpec
from csp_core.onnx_backend import OnnxRuntimeBackend
from csp_core.runtime import BundleRuntime
from csp_server.engine import EngineConfig, InferRequest, PolicyEngine


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    d = tmp_path_factory.mktemp("rt")
    build_bundle(d, FixtureConfig(images={"cam": (32, 32)}, hidden=16))
    return d


class CountingBackend:
    """A backend that wraps another and records which graphs ran: what a Triton backend sees."""

    def __init__(self, inner):
        self.inner = inner
        self.calls: list[tuple[str, int]] = []

    def roles(self):
        return self.inner.roles()

    def io(self, role):
        return self.inner.io(role)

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
