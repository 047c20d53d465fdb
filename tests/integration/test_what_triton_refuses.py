"""Requests the real Triton Inference Server refuses as the client's fault (docs/results/error_corpus/,
tests/e2e/test_error_corpus.py), which ``gssc serve`` answered 200 / OK: it refuses them too, over
HTTP and gRPC, naming the problem (the app in-process, tiny random-weight models, small grid).

- a request parameter with no value: JSON ``null`` (Triton: 400 "parameter 'steps' has invalid
  type") or a gRPC ``InferParameter`` with none of its values set (Triton: INVALID_ARGUMENT "invalid
  value type for 'steps' parameter");
- an HTTP input with JSON ``data`` and a ``binary_data_size`` both (Triton: 400 "Input must set only
  one of the following fields: 'data', 'binary_data_size'").
"""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from support_corpus import HEADER_LENGTH, SCAN, dumps, packed_bits, scan_request
from support_service import REFINER_NAME, SMALL_GRID, error_of, in_process_service

pb = pytest.importorskip("tritonclient.grpc.service_pb2", reason="tritonclient[grpc] is a test extra")
pb_grpc = pytest.importorskip("tritonclient.grpc.service_pb2_grpc")

INFER = f"/v2/models/{REFINER_NAME}/infer"
PACKED = packed_bits(SMALL_GRID)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with in_process_service(tmp_path_factory.mktemp("repo"), grpc=True, warmup_runs=0) as http:
        yield http


@pytest.fixture(scope="module")
def stub(client):
    port = client.app.state.service.settings.grpc_port
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        yield pb_grpc.GRPCInferenceServiceStub(channel)


def scan_infer_request() -> pb.ModelInferRequest:
    request = pb.ModelInferRequest(model_name=REFINER_NAME)
    request.inputs.add(name="scan", datatype="FP32", shape=[1, 2, 4])
    request.raw_input_contents.append(np.asarray(SCAN, "<f4").tobytes())
    request.parameters["steps"].int64_param = 0
    return request


@pytest.mark.parametrize("key", ["steps", "tta", "encoding", "base"])
def test_a_json_parameter_of_null_is_400(client, key):
    parameters = {"steps": 0, key: None}
    message = error_of(client.post(INFER, json=scan_request(parameters=parameters)), 400)
    assert f"request parameters ['{key}'] have no value" in message
    assert client.post(INFER, json=scan_request(parameters={"steps": 0})).status_code == 200


def test_a_grpc_parameter_with_no_value_is_invalid_argument(stub):
    request = scan_infer_request()
    request.parameters["tta"].Clear()  # the key, with none of bool/int64/string/double/uint64 set
    with pytest.raises(grpc.RpcError) as refused:
        stub.ModelInfer(request, timeout=60)
    assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "request parameters ['tta'] have no value" in refused.value.details()
    assert stub.ModelInfer(scan_infer_request(), timeout=60).outputs[0].name == "labels"


def test_json_data_beside_binary_data_is_400(client):
    tensor = {"name": "occupancy", "datatype": "UINT8", "shape": [1, len(PACKED)]}
    tensor["parameters"] = {"binary_data_size": len(PACKED)}
    head = dumps({"inputs": [tensor]})
    headers = {"Content-Type": "application/octet-stream", HEADER_LENGTH: str(len(head))}
    assert client.post(INFER, content=head + PACKED, headers=headers).status_code == 200
    tensor["data"] = [0] * len(PACKED)
    head = dumps({"inputs": [tensor]})
    headers[HEADER_LENGTH] = str(len(head))
    message = error_of(client.post(INFER, content=head + PACKED, headers=headers), 400)
    assert "input 'occupancy': both JSON data and binary_data_size; send one of them" in message
