"""JSON request bodies checked and parsed in time linear in their length, in pieces small enough that
no body holds the event loop.

``json.loads`` is one C call that keeps the GIL throughout: a 1 MiB body of 260,000 empty lists holds
it for 0.1 s even from a worker thread, so the event loop (``/livez``, every other request) waits.
:func:`parse_json` gives the same value as ``json.loads`` but parses a large body as pieces of at most
about :data:`JSON_PIECE_BYTES` each, found from a structural index of the body (its brackets, commas
and colons outside strings, with their depth) that numpy builds without holding the GIL for long;
between two pieces the loop gets the GIL back. A large string is cut between two escapes or two
characters, never inside either.

A quote is escaped when an odd run of backslashes precedes it; the unescaped quotes toggle "inside a
string". That is exact for valid JSON, and for invalid JSON exact up to the first byte the parser
refuses (a backslash outside a string), which lands in some piece, so such a body is refused too.
"""

from __future__ import annotations

import contextlib
import gc
import json
import re
import threading
from typing import Any, Iterator

import numpy as np

JSON_SCAN_CHUNK = 1 << 20
"""Bytes the scans look at per numpy pass: memory stays a few times this whatever the body's size,
and the event loop gets the GIL back between passes."""
JSON_PIECE_BYTES = 32_768
"""The most bytes (about) one ``json.loads`` call of :func:`parse_json` sees: a few milliseconds."""
_QUOTE, _BACKSLASH = ord('"'), ord("\\")
_DEPTH_STEP = np.zeros(256, dtype=np.int8)
_DEPTH_STEP[[ord("["), ord("{")]] = 1
_DEPTH_STEP[[ord("]"), ord("}")]] = -1
_IS_BRACKET = _DEPTH_STEP != 0
_STRUCTURAL = np.zeros(256, dtype=bool)
_STRUCTURAL[list(b"[]{},:")] = True
_WHITESPACE = re.compile(rb"[ \t\n\r]*")
_IS_WHITESPACE = np.zeros(256, dtype=bool)
_IS_WHITESPACE[list(b" \t\n\r")] = True
_CLOSING = {ord("["): ord("]"), ord("{"): ord("}")}


class MalformedJSON(ValueError):
    """The body is not JSON (raised where the pieces do not fit together)."""


def _outside_strings(body: bytes, table: np.ndarray) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """(offset, positions, bytes) of the bytes that ``table`` marks and that lie outside strings, for
    each :data:`JSON_SCAN_CHUNK` of ``body``; the state (inside a string, the backslash run so far)
    carried across chunks. Only the quotes, backslashes and marked bytes are looked at one by one."""
    data = np.frombuffer(body, dtype=np.uint8)
    inside, run_before = 0, 0
    for start in range(0, data.size, JSON_SCAN_CHUNK):
        chunk = data[start : start + JSON_SCAN_CHUNK]
        quotes = np.flatnonzero(chunk == _QUOTE)
        backslashes = np.flatnonzero(chunk == _BACKSLASH)
        runs = np.where(quotes == 0, run_before, 0)  # backslashes just before each quote
        run_start = np.zeros(0, dtype=np.int64)
        if backslashes.size:
            opens = np.concatenate([[True], np.diff(backslashes) != 1])
            run_start = backslashes[np.maximum.accumulate(np.where(opens, np.arange(backslashes.size), 0))]
            last = (np.searchsorted(backslashes, quotes) - 1).clip(0)
            adjacent = (quotes > 0) & (backslashes[last] == quotes - 1)
            carried = np.where(run_start[last] == 0, run_before, 0)
            runs = np.where(adjacent, quotes - run_start[last] + carried, runs)
        unescaped = quotes[runs % 2 == 0]
        marked = np.flatnonzero(table[chunk])
        outside = (np.searchsorted(unescaped, marked) + inside) % 2 == 0
        yield start, marked[outside], chunk[marked[outside]]
        inside = (inside + unescaped.size) % 2
        if backslashes.size and backslashes[-1] == chunk.size - 1:
            tail_start = int(run_start[-1])
            run_before = chunk.size - tail_start + (run_before if tail_start == 0 else 0)
        else:
            run_before = 0


def json_depth(body: bytes) -> int:
    """The deepest nesting of objects and arrays in ``body`` (brackets inside strings do not count),
    found without parsing, in time linear in ``len(body)``: the brackets outside strings summed
    (+1 open, -1 close)."""
    depth = deepest = 0
    for _, _, brackets in _outside_strings(body, _IS_BRACKET):
        if brackets.size:
            levels = np.cumsum(_DEPTH_STEP[brackets], dtype=np.int64) + depth
            deepest = max(deepest, int(levels.max()))
            depth = int(levels[-1])
    return deepest


class JSONTooDeep(ValueError):
    """The body nests deeper than allowed; ``depth`` is how deep it nests."""

    def __init__(self, depth: int, limit: int):
        super().__init__(f"JSON nested too deep: {depth} levels of objects or arrays, at most {limit}")
        self.depth, self.limit = depth, limit


class _Index:
    """The structural bytes of a body outside strings: ``positions``, ``chars`` (uint8) and ``depths``
    (int32: the nesting after the byte, so a bracket's contents sit one deeper). One pass, which stops
    as soon as the nesting passes ``max_depth`` (:class:`JSONTooDeep`, with the full depth)."""

    def __init__(self, body: bytes, max_depth: int):
        positions, chars, depths, depth = [], [], [], 0
        dtype = np.int32 if len(body) < 1 << 31 else np.int64  # a 24 MiB body of numbers: 12 M commas
        for start, found, found_chars in _outside_strings(body, _STRUCTURAL):
            levels = np.cumsum(_DEPTH_STEP[found_chars], dtype=np.int64) + depth
            if levels.size:
                depth = int(levels[-1])
                if int(levels.max()) > max_depth:
                    raise JSONTooDeep(json_depth(body), max_depth)
            positions.append((found + start).astype(dtype))
            chars.append(found_chars)
            depths.append(levels.astype(np.int32))
        self.positions = np.concatenate(positions) if positions else np.zeros(0, dtype)
        self.chars = np.concatenate(chars) if chars else np.zeros(0, np.uint8)
        self.depths = np.concatenate(depths) if depths else np.zeros(0, np.int32)


_GC_LOCK = threading.Lock()
_gc_pauses = 0
_gc_resume = False


@contextlib.contextmanager
def _collections_paused():
    """Automatic garbage collection paused while bodies are parsed (process-wide, so paused from the
    first parse that starts to the last that ends). A body of many small containers, 260,000 empty
    lists in 1 MiB, otherwise sets off full collections, each walking every container parsed so far
    while it holds the GIL: 40-70 ms on a 2-core CPU where the parse's longest hold is otherwise about
    20 ms. Reference counting still frees what the parse makes; a cycle waits for the next collection."""
    global _gc_pauses, _gc_resume
    with _GC_LOCK:
        if _gc_pauses == 0:
            _gc_resume = gc.isenabled()
            gc.disable()
        _gc_pauses += 1
    try:
        yield
    finally:
        with _GC_LOCK:
            _gc_pauses -= 1
            if _gc_pauses == 0 and _gc_resume:
                gc.enable()


def parse_json(body: bytes, max_depth: int) -> Any:
    """``json.loads(body)`` for a body nested at most ``max_depth`` deep (:class:`JSONTooDeep`
    otherwise), in pieces of about :data:`JSON_PIECE_BYTES` (the module docstring), with automatic
    garbage collection paused meanwhile (:func:`_collections_paused`)."""
    with _collections_paused():
        return _parse_json(body, max_depth)


def _parse_json(body: bytes, max_depth: int) -> Any:
    encoding = json.detect_encoding(body)
    if encoding == "utf-8-sig":
        body = body[3:]
    elif encoding != "utf-8":  # UTF-16 / UTF-32, as json.loads accepts them: scanned as UTF-8
        body = body.decode(encoding, "surrogatepass").encode("utf-8", "surrogatepass")
    index = _Index(body, max_depth)
    if len(body) <= 2 * JSON_PIECE_BYTES:
        return json.loads(body)
    start, end = _strip(body, 0, len(body))
    return _value(body, index, start, end)


def _strip(body: bytes, start: int, end: int) -> tuple[int, int]:
    """``body[start:end]`` without its JSON whitespace at either end (no copy of the span)."""
    start = _WHITESPACE.match(body, start, end).end()
    while end > start:  # from the end, a block at a time: a run of whitespace costs no Python loop per byte
        low = max(start, end - JSON_PIECE_BYTES)
        block = np.frombuffer(body, dtype=np.uint8, offset=low, count=end - low)
        solid = np.flatnonzero(~_IS_WHITESPACE[block])
        if solid.size:
            return start, low + int(solid[-1]) + 1
        end = low
    return start, end


def _value(body: bytes, index: _Index, start: int, end: int) -> Any:
    """The value that is exactly ``body[start:end]`` (stripped)."""
    if end - start <= 2 * JSON_PIECE_BYTES:
        return json.loads(body[start:end])
    first, stop = np.searchsorted(index.positions, [start, end])
    if first == stop:  # no brackets outside strings: a string (or garbage json.loads refuses)
        return _string(body, start, end) if body[start] == _QUOTE else json.loads(body[start:end])
    opening = body[start]
    if index.positions[first] != start or opening not in _CLOSING:
        raise MalformedJSON(f"unexpected data at byte {start}")
    last = stop - 1
    if index.positions[last] != end - 1 or body[end - 1] != _CLOSING[opening]:
        raise MalformedJSON(
            f"unexpected data at byte {end - 1}: the {chr(opening)} at byte {start} is not closed there"
        )
    level = index.depths[first]
    inner = slice(first + 1, last)
    at_level = index.depths[inner] == level
    commas = index.positions[inner][at_level & (index.chars[inner] == ord(","))]
    bounds = np.concatenate([[start], commas, [end - 1]])  # the separators around each member
    if commas.size == 0 and _WHITESPACE.fullmatch(body, start + 1, end - 1):
        return [] if opening == ord("[") else {}
    if opening == ord("["):
        return _array(body, index, bounds)
    colons = index.positions[inner][at_level & (index.chars[inner] == ord(":"))]
    if np.any(np.diff(np.searchsorted(colons, bounds)) != 1):
        raise MalformedJSON(f"the object at byte {start} has a member that is not one 'name: value'")
    return _object(body, index, bounds, colons)


def _groups(bounds: np.ndarray) -> Iterator[tuple[int, int]]:
    """Runs of members (between ``bounds[i]`` and ``bounds[j]``, j > i) that are each either one
    large member or members spanning about :data:`JSON_PIECE_BYTES` at most."""
    lengths = np.diff(bounds) - 1
    targets = np.arange(bounds[0], bounds[-1], JSON_PIECE_BYTES)
    large = np.flatnonzero(lengths > JSON_PIECE_BYTES)
    cuts = np.unique(
        np.concatenate([np.searchsorted(bounds, targets, side="right") - 1, large, large + 1, [0, bounds.size - 1]])
    )
    yield from zip(cuts[:-1].tolist(), cuts[1:].tolist())


def _array(body: bytes, index: _Index, bounds: np.ndarray) -> list:
    values: list = []
    for i, j in _groups(bounds):
        low, high = int(bounds[i]) + 1, int(bounds[j])
        if j == i + 1 and high - low > JSON_PIECE_BYTES:
            values.append(_value(body, index, *_strip(body, low, high)))
            continue
        piece = json.loads(b"[" + body[low:high] + b"]")
        if len(piece) != j - i:  # an empty member: "[1,,2]" cut between the commas
            raise MalformedJSON(f"an empty array member near byte {low}")
        values.extend(piece)
    return values


def _object(body: bytes, index: _Index, bounds: np.ndarray, colons: np.ndarray) -> dict:
    members: dict = {}
    for i, j in _groups(bounds):
        low, high = int(bounds[i]) + 1, int(bounds[j])
        if j == i + 1 and high - low > JSON_PIECE_BYTES:
            colon = int(colons[np.searchsorted(colons, low)])
            name = _value(body, index, *_strip(body, low, colon))
            if not isinstance(name, str):
                raise MalformedJSON(f"an object member's name near byte {low} is not a string")
            members[name] = _value(body, index, *_strip(body, colon + 1, high))
            continue
        members.update(json.loads(b"{" + body[low:high] + b"}"))  # a repeated name: the last wins, as json.loads
    return members


def _string(body: bytes, start: int, end: int) -> str:
    """A large JSON string ``body[start:end]`` (quotes included), decoded in pieces cut before an
    escape (but not between the two halves of a surrogate pair) or before an ASCII character with no
    backslash in the six bytes ahead of it (so no escape is split), never inside a UTF-8 sequence."""
    if end - start < 2 or body[end - 1] != _QUOTE:
        raise MalformedJSON(f"unterminated string starting at byte {start}")
    content = np.frombuffer(body, dtype=np.uint8, offset=start + 1, count=end - start - 2)
    positions = np.arange(content.size, dtype=np.int64)
    backslash = content == _BACKSLASH
    last_plain = np.maximum.accumulate(np.where(backslash, -1, positions))
    run_before = np.concatenate([[0], positions[:-1] - last_plain[:-1]])  # backslashes just before each byte
    escape = backslash & (run_before % 2 == 0)
    low, high = np.zeros(content.size, dtype=bool), np.zeros(content.size, dtype=bool)
    if content.size > 3:  # \uDC00-\uDFFF continues a pair that \uD800-\uDBFF six bytes before opened
        u, d, x = content[1:-2] == ord("u"), np.isin(content[2:-1], list(b"dD")), content[3:]
        low[:-3] = escape[:-3] & u & d & np.isin(x, list(b"cdefCDEF"))
        high[:-3] = escape[:-3] & u & d & np.isin(x, list(b"89abAB"))
    pair_half = low & np.concatenate([np.zeros(6, dtype=bool), high[:-6]])[: content.size]
    seen = np.concatenate([[0], np.cumsum(backslash, dtype=np.int64)])  # backslashes before each byte
    recent = seen[positions] - seen[np.maximum(positions - 6, 0)]  # ... among the six bytes before it
    safe = np.flatnonzero((escape & ~pair_half) | ((content < 0x80) & ~backslash & (recent == 0)))
    after = np.searchsorted(safe, np.arange(JSON_PIECE_BYTES, content.size, JSON_PIECE_BYTES))
    cuts = np.unique(np.concatenate([[0], safe[after[after < safe.size]], [content.size]]))
    text = body[start + 1 : end - 1]
    return "".join(json.loads(b'"' + text[a:b] + b'"') for a, b in zip(cuts[:-1].tolist(), cuts[1:].tolist()))
