"""Triton Python-backend model: one graph of a CSP bundle, run with onnxruntime.

``csp-triton repo --kind python`` copies this file to ``REPO/<model>/<version>/model.py``
beside the graph. It runs inside the Python backend's stub process, not in the gateway, so
it imports only numpy, onnxruntime and ``triton_python_backend_utils`` (the stub's
environment, ``EXECUTION_ENV_PATH``, has no csp packages; with numpy 2 the stub of the
``nvidia-pytriton`` wheel fails every response, so that environment pins ``numpy<2``).

Parameters read from the model config (written by the repository writer):
``csp_graph`` (file in the version directory), ``csp_providers`` (``auto``: CUDA on a GPU
instance when onnxruntime has it, else CPU; ``cpu``, ``cuda``, ``tensorrt``) and
``intra_op_threads`` (0: onnxruntime's default).

Dynamic batching hands ``execute`` several requests at once: they run as one
``session.run`` over their concatenation, and each gets back its own rows.
"""

import json
import os

import numpy as np
import triton_python_backend_utils as pb_utils


class TritonPythonModel:
    def initialize(self, args):
        import onnxruntime as ort

        config = json.loads(args["model_config"])
        params = {k: v.get("string_value", "") for k, v in config.get("parameters", {}).items()}
        path = os.path.join(args["model_repository"], args["model_version"], params["csp_graph"])
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(params.get("intra_op_threads") or 0)
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        providers = self._providers(ort, params.get("csp_providers", "auto"), args)
        self.session = ort.InferenceSession(path, sess_options=so, providers=providers)
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o["name"] for o in config["output"]]
        pb_utils.Logger.log_info(
            f"{args['model_name']} v{args['model_version']}: {params['csp_graph']} on "
            f"{self.session.get_providers()} (instance {args['model_instance_name']})"
        )

    @staticmethod
    def _providers(ort, spec, args):
        available = ort.get_available_providers()
        on_gpu = args.get("model_instance_kind") == "GPU"
        device = int(args.get("model_instance_device_id") or 0)
        cuda = ("CUDAExecutionProvider", {"device_id": device})
        if spec == "cpu" or not on_gpu:
            return ["CPUExecutionProvider"]
        out = []
        if spec == "tensorrt" and "TensorrtExecutionProvider" in available:
            out.append(("TensorrtExecutionProvider", {"device_id": device}))
        if "CUDAExecutionProvider" in available:
            out.append(cuda)
        elif spec in ("cuda", "tensorrt"):
            raise RuntimeError(f"csp_providers={spec} but this onnxruntime has only {available}")
        return [*out, "CPUExecutionProvider"]

    def execute(self, requests):
        try:
            feeds_each = [
                {n: pb_utils.get_input_tensor_by_name(r, n).as_numpy() for n in self.inputs} for r in requests
            ]
            sizes = [f[self.inputs[0]].shape[0] for f in feeds_each]
            if len(requests) == 1:
                feeds = feeds_each[0]
            else:
                feeds = {n: np.concatenate([f[n] for f in feeds_each]) for n in self.inputs}
            outs = self.session.run(self.outputs, feeds)
        except Exception as exc:  # one bad batch answers errors; the model stays loaded
            err = pb_utils.TritonError(f"{type(exc).__name__}: {exc}")
            return [pb_utils.InferenceResponse(output_tensors=[], error=err) for _ in requests]
        responses = []
        start = 0
        for b in sizes:
            tensors = [
                pb_utils.Tensor(n, np.ascontiguousarray(o[start : start + b]))
                for n, o in zip(self.outputs, outs, strict=True)
            ]
            responses.append(pb_utils.InferenceResponse(output_tensors=tensors))
            start += b
        return responses

    def finalize(self):
        self.session = None
