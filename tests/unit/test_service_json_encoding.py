"""The off-loop JSON encoding of large answers (service.routes.deps): chunked arrays spliced into the
answer give exactly the bytes one ``json.dumps`` of the ``tolist()`` would (Starlette's JSONResponse
format), whatever the client's own text holds, and across chunk boundaries."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.routes import deps


def reference(content) -> bytes:
    return json.dumps(content, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")).encode()


@pytest.mark.parametrize("dtype", ["u1", "<u2", "<f4", "bool"])
@pytest.mark.parametrize("size", [0, 1, deps.JSON_ARRAY_CHUNK, 3 * deps.JSON_ARRAY_CHUNK + 5])
def test_chunked_arrays_spliced_in_equal_one_json_dumps(dtype, size):
    rng = np.random.default_rng(size)
    array = (rng.random(size) * 300).astype(dtype) if dtype != "bool" else rng.random(size) < 0.5
    other = rng.integers(0, 20, 7).astype("u1")
    text = 'client "gssc-raw-0" text \ud800'.encode("utf-8", "surrogatepass").decode("utf-8", "replace")
    content = {
        "id": text,
        "outputs": [{"name": "a", "data": deps.json_array(array)}, {"name": "b", "data": deps.json_array(other)}],
        "x": 1.5,
    }
    expected = {
        "id": text,
        "outputs": [{"name": "a", "data": array.tolist()}, {"name": "b", "data": other.tolist()}],
        "x": 1.5,
    }
    assert deps.json_bytes(content) == reference(expected)


def test_other_objects_still_fail_and_nan_is_refused():
    with pytest.raises(TypeError):
        deps.json_bytes({"a": object()})
    with pytest.raises(ValueError):
        deps.json_array(np.array([np.nan], dtype=np.float32))
