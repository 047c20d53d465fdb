"""The inference protocol's request parameters this service takes, and their checks: shared by its
HTTP and gRPC frontends (:mod:`service.dataplane`) and the Triton export's Python-backend model
(:mod:`service.triton_backend`), which cannot import the service's telemetry (Triton's backend stub
fails to load the ``_ssl`` that ``prometheus_client`` imports)."""

from __future__ import annotations

from typing import Any

from models.outputs import LABEL_ENCODINGS
from service.errors import BadInput

PARAMETER_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "base": ((str,), "a string"),
    "steps": ((int,), "an integer"),
    "tta": ((str,), "a string"),
    "bev": ((str,), "a string"),
    "encoding": ((str,), "a string"),
    "binary_data_output": ((bool,), "true or false"),
    "timeout": ((int, float), "a number"),
}
"""The inference protocol's request parameters this service takes, and their types."""


def short(value: Any, limit: int = 200) -> str:
    """``repr(value)`` cut to ``limit`` characters, for messages that quote client input."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text):,} characters)"


def check_parameters(parameters: Any) -> dict:
    """The request's parameters checked before any work: known names, each with a value, types as
    the protocol and this service define them; 400 naming the field otherwise."""
    if parameters is None:
        parameters = {}
    if not isinstance(parameters, dict):
        raise BadInput(f"parameters must be a JSON object, got {type(parameters).__name__}")
    unknown = sorted(set(parameters) - set(PARAMETER_TYPES))
    if unknown:
        raise BadInput(f"unknown request parameters {short(unknown)}; known: {sorted(PARAMETER_TYPES)}")
    # the protocol's parameter is a string, a number or a boolean: a null (JSON) or an InferParameter
    # with none of its values set (gRPC) is no value at all, refused as Triton refuses it
    empty = sorted(key for key, value in parameters.items() if value is None)
    if empty:
        raise BadInput(
            f"request parameters {empty} have no value; a parameter is a string, a number or true/false "
            "(leave a parameter out for its default)"
        )
    for key, (types, what) in PARAMETER_TYPES.items():
        value = parameters.get(key)
        if value is not None and (not isinstance(value, types) or (bool not in types and isinstance(value, bool))):
            raise BadInput(f"parameter {key} must be {what}, got {short(value)}")
    encoding = parameters.get("encoding", "train")
    if encoding not in LABEL_ENCODINGS:
        raise BadInput(f"parameter encoding must be 'train' or 'raw', got {short(encoding)}")
    return parameters
