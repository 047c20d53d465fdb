"""The body checks of the service's JSON routes (``service.routes.json_text``): the nesting pre-check
is exact against a brute-force reference (the depth of the parsed value) and linear in the body's
length, including the bodies that made the earlier regex-based check quadratic (an unterminated
string of escaped quotes: 128 KB took 41 s); the parse in pieces gives what ``json.loads`` gives
(the reference), value or refusal, wherever the pieces are cut."""

from __future__ import annotations

import json
import random
import time

import pytest

from service.routes import json_text
from service.routes.json_text import json_depth, parse_json


def nesting(value) -> int:
    """Reference: the depth of a parsed JSON value (objects and arrays count one level each)."""
    if isinstance(value, dict):
        return 1 + max((nesting(v) for v in value.values()), default=0)
    if isinstance(value, list):
        return 1 + max((nesting(v) for v in value), default=0)
    return 0


def tricky_string(rng: random.Random) -> str:
    """Text full of what a string-aware scan can get wrong: quotes, backslash runs, brackets."""
    pieces = ['"', "\\", "\\\\", "[", "]", "{", "}", "a", ",", ":", "é", "\u2028", "\ud83d\ude00", "\udc00", " "]
    return "".join(rng.choice(pieces) for _ in range(rng.randint(0, 12)))


def random_value(rng: random.Random, depth: int):
    if depth == 0 or rng.random() < 0.25:
        return rng.choice([tricky_string(rng), 1, -2.5, None, True, ""])
    if rng.random() < 0.5:
        return [random_value(rng, depth - 1) for _ in range(rng.randint(0, 3))]
    return {tricky_string(rng): random_value(rng, depth - 1) for _ in range(rng.randint(0, 3))}


@pytest.mark.parametrize("chunk", [1, 2, 3, 7, json_text.JSON_SCAN_CHUNK])
def test_depth_matches_the_parsed_value_across_chunk_boundaries(monkeypatch, chunk):
    monkeypatch.setattr(json_text, "JSON_SCAN_CHUNK", chunk)
    rng = random.Random(chunk)
    for _ in range(150):
        value = random_value(rng, rng.randint(0, 8))
        text = json.dumps(value, ensure_ascii=rng.random() < 0.5).encode("utf-8", "surrogatepass")
        assert json_depth(text) == nesting(value), text


@pytest.mark.parametrize(
    "body,depth",
    [
        (b"", 0),
        (b'"[[["', 0),
        (b'["\\\\"]', 1),  # an escaped backslash, then the closing quote
        (b'["\\\\\\"]"]', 1),  # \\ then \" inside the string: the string ends at the last quote
        (b'[["\\"[["]]', 2),
        (b"[" * 70 + b"]" * 70, 70),
    ],
)
def test_depth_of_hand_made_bodies(body, depth):
    assert json_depth(body) == depth


def test_depth_check_is_linear_on_escaped_quotes():
    """``{"a":"`` + ``\\"`` x 64,000 + ``}`` took 41 s under the regex check; 1 MiB of it (45 minutes
    there) must now take well under a second, and so must 1 MiB of backslashes or of brackets."""
    bodies = [
        b'{"a":"' + b'\\"' * 64_000 + b"}",  # the 128 KB body first: the old check fails it after 41 s
        b'{"a":"' + b'\\"' * (1 << 19) + b"}",
        b'{"a":"' + b"\\" * (1 << 20) + b"}",
        b"[" * (1 << 20),
    ]
    for body in bodies:
        started = time.perf_counter()
        json_depth(body)
        assert time.perf_counter() - started < 1.0
    assert json_depth(bodies[1]) == 1 and json_depth(bodies[3]) == 1 << 20


def outcome(parse, body: bytes):
    try:
        return ("value", parse(body))
    except (ValueError, RecursionError):
        return ("refused", None)


def mutations(rng: random.Random, text: bytes) -> list[bytes]:
    """The body and broken variants of it: a byte deleted, doubled or replaced by a structural one."""
    out = [text, text + b" ", b" \n" + text + b"\t "]
    for _ in range(6):
        if text:
            at = rng.randrange(len(text))
            out.append(text[:at] + text[at + 1 :])
            out.append(text[:at] + text[at : at + 1] * 2 + text[at + 1 :])
            out.append(text[:at] + rng.choice([b",", b":", b"]", b"}", b'"', b"\\", b" ", b"[]"]) + text[at + 1 :])
    return out


@pytest.mark.parametrize("piece", [1, 4, 9, 64])
def test_parse_in_pieces_gives_what_json_loads_gives(monkeypatch, piece):
    """Tiny pieces force every cut (arrays, objects, long strings) that a 24 MiB body would see."""
    monkeypatch.setattr(json_text, "JSON_PIECE_BYTES", piece)
    rng = random.Random(piece)
    for _ in range(150):
        value = random_value(rng, rng.randint(0, 5))
        text = json.dumps(value, ensure_ascii=rng.random() < 0.5, indent=rng.choice([None, 1])).encode(
            "utf-8", "surrogatepass"
        )
        for body in mutations(rng, text):
            if json_depth(body) > 64:
                continue
            expected, got = outcome(json.loads, body), outcome(lambda b: parse_json(b, 64), body)
            assert got == expected, body


def test_parse_in_pieces_handles_utf16_and_the_utf8_bom(monkeypatch):
    monkeypatch.setattr(json_text, "JSON_PIECE_BYTES", 4)
    value = {"name": ["é" * 20, 1, {"x": [None] * 10}]}
    for body in (json.dumps(value).encode("utf-16"), b"\xef\xbb\xbf" + json.dumps(value).encode()):
        assert parse_json(body, 64) == json.loads(body) == value


def test_no_piece_of_a_large_body_exceeds_the_bound(monkeypatch):
    """Every json.loads call parse_json makes on 1 MiB bodies (of numbers, empty lists, one escaped
    string, one object of many members) sees at most about twice the piece size."""
    seen = []
    real_loads = json.loads

    def loads(text, *args, **kwargs):
        seen.append(len(text))
        return real_loads(text, *args, **kwargs)

    monkeypatch.setattr(json_text.json, "loads", loads)
    bodies = [
        b'{"a":[' + b"0," * (1 << 19) + b"0]}",
        b"[" + b"[]," * (1 << 18) + b"[]]",
        b'{"s":"' + b'\\"' * (1 << 19) + b'"}',
        json.dumps({f"k{i}": i for i in range(1 << 16)}).encode(),
    ]
    for body in bodies:
        seen.clear()
        assert parse_json(body, 64) == real_loads(body)
        assert max(seen) <= 2 * json_text.JSON_PIECE_BYTES + 2, len(body)


def test_too_deep_names_the_full_depth_even_in_utf16():
    with pytest.raises(json_text.JSONTooDeep) as raised:
        parse_json(("{" + '"a":[' * 100 + "]" * 100 + "}").encode("utf-16"), 64)
    assert raised.value.depth == 101
    # an escaped quote in UTF-16 ("\\" then '"', each two bytes) still does not end the string
    assert parse_json(json.dumps({"a": '"[[[' * 40}).encode("utf-16-le"), 2) == {"a": '"[[[' * 40}


@pytest.mark.parametrize("enabled", [True, False])
def test_parse_json_pauses_garbage_collection_and_restores_it(monkeypatch, enabled):
    """Collections are off while the pieces are parsed (a body of many small containers otherwise sets
    off full collections holding the GIL) and back as they were afterwards, after an error too."""
    import gc

    seen = []
    real_loads = json.loads

    def loads(*args, **kwargs):
        seen.append(gc.isenabled())
        return real_loads(*args, **kwargs)

    monkeypatch.setattr(json_text.json, "loads", loads)
    body = b'{"a":[' + b"[]," * 100_000 + b"0]}"
    was = gc.isenabled()
    try:
        gc.enable() if enabled else gc.disable()
        value = json_text.parse_json(body, 64)
        assert len(value["a"]) == 100_001 and seen and not any(seen)
        assert gc.isenabled() is enabled
        with pytest.raises(json_text.JSONTooDeep):
            json_text.parse_json(b"[" * 100 + b"]" * 100, 64)
        assert gc.isenabled() is enabled
    finally:
        gc.enable() if was else gc.disable()
