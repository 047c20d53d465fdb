"""The real-scan tables of README.md and docs/real.md, printed from the committed ``gssc realscans`` JSON.

    python deploy/training/real_tables.py LABEL=RESULT.json[:variant,variant] ...

Each argument is one table block: ``LABEL`` names the pair, ``RESULT.json`` is a ``gssc realscans --json``
file, and the optional variant list picks its rows (default: every variant the file holds). Printed: one
scores table (point mIoU with its bootstrap interval, point accuracy, voxel mIoU, completion IoU), the paired
differences refined - base, and the per-class point IoU of base and refined N = 1 with the change, so that a
class the refiner damages shows."""

from __future__ import annotations

import json
import sys
from pathlib import Path

NAMES = {
    "base": "base",
    "refined_n1": "refined N = 1",
    "refined_n1_d4": "refined N = 1 + D4",
    "refined_n1_empty_base": "refiner on an all-empty base",
    "trivial_height_bands": "height bands (fitted on 09)",
    "trivial_all_road": "all road",
}


def _f(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def _ci(ci) -> str:
    return f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def block(label: str, path: Path, variants: list[str] | None) -> str:
    r = json.loads(path.read_text())
    pl, vl = r["point_level"], r.get("voxel_level")
    variants = variants or list(pl["variants"])
    head = (
        f"{label}: split {r['split']} (sequence {', '.join(r['sequences'])}), {len(pl['scans'])} scans, "
        f"{pl['sequences']} sequence(s); voxel level {len(vl['frames']) if vl else 0} accumulated targets "
        f"(`{path}`)"
    )
    lines = [
        head,
        "",
        "| variant | point mIoU % [95 % CI] | point accuracy % [95 % CI] | voxel mIoU % | completion IoU % |",
        "|---|---:|---:|---:|---:|",
    ]
    for v in variants:
        s, iv = pl["variants"][v], pl["bootstrap"]["intervals"][v]
        vs = vl["variants"][v] if vl else {}
        lines.append(
            f"| {NAMES.get(v, v)} | {_f(s['miou'])} {_ci(iv['miou'])} | {_f(s['accuracy'])} {_ci(iv['accuracy'])} "
            f"| {_f(vs.get('miou'))} | {_f(vs.get('completion_iou'))} |"
        )
    pairs = [(k, d) for k, d in pl["bootstrap"]["paired"].items() if k.split(" - ")[0] in variants]
    if pairs:
        lines += [
            "",
            "| paired difference, 95 % CI | point mIoU pp | point accuracy pp | voxel mIoU pp | completion IoU pp |",
            "|---|---:|---:|---:|---:|",
        ]
        for k, d in pairs:
            vd = vl["bootstrap"]["paired"].get(k) if vl else None
            a, b = k.split(" - ")
            lines.append(
                f"| {NAMES.get(a, a)} − {NAMES.get(b, b)} | {_ci(d['miou'])} | {_ci(d['accuracy'])} | "
                f"{_ci(vd['miou']) if vd else '–'} | {_ci(vd['completion_iou']) if vd else '–'} |"
            )
    if "base" in pl["variants"] and "refined_n1" in pl["variants"]:
        b, n1 = pl["variants"]["base"]["per_class"], pl["variants"]["refined_n1"]["per_class"]
        present = pl["variants"]["base"]["present"]
        lines += [
            "",
            "| point IoU % | " + " | ".join(present) + " |",
            "|---|" + "---:|" * len(present),
            "| base | " + " | ".join(_f(b[c]) for c in present) + " |",
            "| refined N = 1 | " + " | ".join(_f(n1[c]) for c in present) + " |",
            "| change pp | " + " | ".join(f"{n1[c] - b[c]:+.2f}" for c in present) + " |",
        ]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    out = []
    for arg in argv:
        label, _, rest = arg.partition("=")
        path, _, variants = rest.partition(":")
        out.append(block(label, Path(path), variants.split(",") if variants else None))
    print("\n\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
