"""The Open Inference Protocol datatype table lives once, in ``models.outputs.OIP_DATATYPES`` (the client
encodes and decodes with it, and so does the server's core, ``service.dataplane``); the gRPC contents fields
must name only datatypes in it."""

from __future__ import annotations

from models.outputs import DATATYPE_OF, OIP_DATATYPES

# the protocol's fixed-size tensor datatypes (kserve/open-inference-protocol, "Tensor Data Types"; BYTES is
# variable-sized and has no numpy dtype) with their sizes in bytes
SPEC_SIZES = {
    "BOOL": 1, "UINT8": 1, "UINT16": 2, "UINT32": 4, "UINT64": 8, "INT8": 1, "INT16": 2, "INT32": 4,
    "INT64": 8, "FP16": 2, "FP32": 4, "FP64": 8,
}  # fmt: skip


def test_the_table_holds_every_fixed_size_datatype_of_the_protocol():
    assert {name: dtype.itemsize for name, dtype in OIP_DATATYPES.items()} == SPEC_SIZES
    assert all(dtype.byteorder in ("=", "<", "|") for dtype in OIP_DATATYPES.values())  # little-endian on the wire
    assert all(DATATYPE_OF[dtype.name] == name for name, dtype in OIP_DATATYPES.items())


def test_the_server_decodes_with_the_table():
    from service.dataplane import DATATYPES
    from service.grpc_server import _CONTENTS

    assert DATATYPES is OIP_DATATYPES
    assert set(_CONTENTS) <= set(OIP_DATATYPES)


def test_the_client_encodes_with_the_table():
    from clients import client, grpc_client

    assert client.OIP_DATATYPES is OIP_DATATYPES and grpc_client.OIP_DATATYPES is OIP_DATATYPES
