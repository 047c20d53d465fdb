"""The Triton Python-backend model of ``gssc export triton --pipeline`` (copied to
``REPO/<name>/1/model.py``; :mod:`service.triton_pipeline` writes the rest). It serves what
``gssc serve`` serves through the same code: the inputs are decoded by :mod:`service.inputs`, the
request parameters checked as :mod:`service.dataplane` checks them, the models run in one
:class:`models.pipeline.RefinementPipeline` (base, BEV, N steps, D4 TTA) and every output is encoded
by :mod:`models.outputs`.

Tensors cross the stub by DLPack both ways: the wheel's stub was built against numpy 1, and under
numpy 2 ``pb_utils.Tensor(name, ndarray)`` and ``as_numpy()`` give empty buffers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.utils.dlpack
import triton_python_backend_utils as pb_utils  # only inside Triton's Python backend

from models.outputs import OUTPUTS, OutputUnavailable, output_names
from models.pipeline import BEV_MODES, PipelineRequest, RefinementPipeline
from models.tta import TTA_MODES
from service.codecs import Grid
from service.errors import ServiceError
from service.inputs import Limits, fills_base_labels, frames_of, input_names, tensor_input
from service.parameters import check_parameters


def _array(tensor) -> np.ndarray:
    """A request tensor as numpy, copied out of Triton's buffer (through DLPack)."""
    return torch.utils.dlpack.from_dlpack(tensor.to_dlpack()).numpy().copy()


def _tensor(name: str, array: np.ndarray):
    return pb_utils.Tensor.from_dlpack(
        name, torch.utils.dlpack.to_dlpack(torch.from_numpy(np.ascontiguousarray(array)))
    )


class TritonPythonModel:
    def initialize(self, args):
        config = json.loads(args["model_config"])
        params = {k: v["string_value"] for k, v in config.get("parameters", {}).items()}
        version = Path(args["model_repository"]) / args["model_version"]
        # a KIND_GPU instance runs on its own GPU (the tensors still cross the stub in CPU memory)
        gpu = args.get("model_instance_kind") == "GPU"
        self.pipeline = RefinementPipeline.from_pretrained(
            version / "refiner",
            base=version / "base",
            execution_path=params["execution_path"],
            device=f"cuda:{args['model_instance_device_id']}" if gpu else "cpu",
        )
        self.grid = Grid(tuple(json.loads(params["grid"])))
        self.limits = Limits(self.grid, int(params["max_scan_points"]))
        self.default_steps = int(params["default_steps"])
        self.max_steps = int(params["max_steps"])
        self.default_tta = params["default_tta"]
        self.base_name = params["base_name"]
        self.datatypes = {t["name"]: t["data_type"].removeprefix("TYPE_") for t in config["input"]}

    def _prepare(self, request) -> tuple[list, dict]:
        """(decoded frames, settings) of one request; :class:`ServiceError` naming the problem."""
        parameters = check_parameters(json.loads(request.parameters() or "{}"))
        if parameters.get("encoding", "train") != "train":
            raise ServiceError("this export sends labels as UINT8 train ids (its config fixes each datatype)")
        inputs = []
        for name in input_names():
            tensor = pb_utils.get_input_tensor_by_name(request, name)
            if tensor is not None:
                inputs.append(tensor_input(name, self.datatypes[name], _array(tensor), self.grid))
        frames = frames_of(inputs, self.limits)
        base = parameters.get("base")
        client_base = fills_base_labels(inputs)
        if base not in (None, "client" if client_base else self.base_name):
            raise ServiceError(f"unknown base {base!r}; this export holds {self.base_name!r}", status=404)
        steps = self.default_steps if parameters.get("steps") is None else parameters["steps"]
        if not 0 <= steps <= self.max_steps:
            raise ServiceError(f"steps must lie in 0..{self.max_steps} (0 = base only), got {steps}", status=422)
        tta = parameters.get("tta") or self.default_tta
        if tta not in TTA_MODES:
            raise ServiceError(f"tta must be one of {TTA_MODES}, got {tta!r}", status=422)
        bev = parameters.get("bev") or "base"
        if bev not in BEV_MODES:
            raise ServiceError(f"bev must be one of {BEV_MODES}, got {bev!r}", status=422)
        return frames, {"steps": steps, "tta": tta, "bev": bev}

    def execute(self, requests):
        responses: list = [None] * len(requests)
        prepared: dict[int, tuple[list, dict]] = {}
        for i, request in enumerate(requests):
            try:
                prepared[i] = self._prepare(request)
            except ServiceError as exc:
                responses[i] = _error(str(exc), exc.status)
        # one run_batch for every frame of the batch: requests sharing (steps, tta, bev) share each forward
        runs = [
            PipelineRequest(occupancy=f.occupancy, base_labels=f.base_labels, scan=f.scan, **settings)
            for frames, settings in prepared.values()
            for f in frames
        ]
        try:
            outputs = iter(self.pipeline.run_batch(runs))
        except ValueError as exc:  # a frame the pipeline refuses: the whole batch fails, each request says why
            return [r or _error(str(exc), 400) for r in responses]
        everything = set(output_names())
        for i, (frames, _) in prepared.items():
            frame_outputs = [next(outputs) for _ in frames]
            names = list(requests[i].requested_output_names()) or ["labels"]
            # Triton names every output when a request names none: leave out what it cannot give
            quiet = set(names) == everything
            tensors = []
            try:
                for name in names:
                    spec = OUTPUTS.get(name)
                    try:
                        arrays = [spec.encode(out) for out in frame_outputs]
                    except OutputUnavailable:
                        if quiet:
                            continue
                        raise
                    tensors.append(_tensor(name, np.stack(arrays)))
                responses[i] = pb_utils.InferenceResponse(output_tensors=tensors)
            except OutputUnavailable as exc:
                responses[i] = _error(str(exc), 422)
        return responses


def _error(message: str, status: int):
    code = pb_utils.TritonError.INVALID_ARG if 400 <= status < 500 else pb_utils.TritonError.INTERNAL
    if status == 404:
        code = pb_utils.TritonError.NOT_FOUND
    return pb_utils.InferenceResponse(error=pb_utils.TritonError(message, code))
