"""Reading the official checkpoint key listings of ``../shared/reference/*_state_dict.txt``.

The listings use a compact notation inside fenced code blocks:

- ``prefix.weight [32,32,3,3]``: one tensor;
- ``prefix.{weight [32,32,3,3], bias [32]}``: several tensors with their own shapes;
- ``prefix.{weight,bias,running_mean,running_var} [8] +num_batches_tracked []``: several tensors
  sharing one shape, plus an optional extra tensor of its own shape.

Lines that are ``...`` (an elided listing) are reported, so callers know a listing is partial.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

_SHAPE = r"\[([0-9, ]*)\]"


def _shape(text: str) -> tuple[int, ...]:
    text = text.strip()
    return tuple(int(s) for s in text.split(",")) if text else ()


def parse_layout_line(line: str) -> dict[str, tuple[int, ...]]:
    """One listing line -> ``{key: shape}``; raises ``ValueError`` for a line it cannot read."""
    line = line.strip()
    m_extra = re.search(r"\s\+(\w+)\s+" + _SHAPE + r"\s*$", line)
    if m_extra:
        extra_name, extra_shape = m_extra.group(1), _shape(m_extra.group(2))
        line = line[: m_extra.start()].rstrip()
    m_brace = re.fullmatch(r"(.*?)\{(.*)\}(?:\s+" + _SHAPE + r")?", line)
    out: dict[str, tuple[int, ...]] = {}
    if m_brace:
        prefix, body, shared = m_brace.group(1), m_brace.group(2), m_brace.group(3)
        if shared is not None:
            for name in body.split(","):
                out[prefix + name.strip()] = _shape(shared)
        else:
            for item in re.finditer(r"(\w+)\s+" + _SHAPE, body):
                out[prefix + item.group(1)] = _shape(item.group(2))
            if not out:
                raise ValueError(f"cannot read layout line {line!r}")
    else:
        m = re.fullmatch(r"(\S+)\s+" + _SHAPE, line)
        if not m:
            raise ValueError(f"cannot read layout line {line!r}")
        out[m.group(1)] = _shape(m.group(2))
        prefix = m.group(1).rsplit(".", 1)[0] + "."
    if m_extra:
        out[prefix + extra_name] = extra_shape
    return out


def read_layout(path: str | os.PathLike) -> tuple[dict[str, tuple[int, ...]], bool]:
    """All keys of the fenced blocks of a listing -> ``({key: shape}, complete)``.

    ``complete`` is False when a block contains an elision line (``...``).
    """
    text = Path(path).read_text()
    layout: dict[str, tuple[int, ...]] = {}
    complete = True
    for block in re.findall(r"```\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            if not line.strip():
                continue
            if line.strip() == "...":
                complete = False
                continue
            for key, shape in parse_layout_line(line).items():
                if key in layout and layout[key] != shape:
                    raise ValueError(f"{path}: key {key} listed twice with shapes {layout[key]} and {shape}")
                layout[key] = shape
    return layout, complete
