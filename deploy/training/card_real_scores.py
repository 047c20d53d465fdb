"""Write the held-out real-scan scores into the real pair's model cards.

    python deploy/training/card_real_scores.py docs/results/real/heldout_08_real_v1_pair.json BASE_DIR REFINER_DIR

``metrics`` of each card: the official voxel-level scores on the accumulated targets of the held-out
sequence (its own variant: ``base`` / ``refined_n1``), the point-level mIoU and accuracy with their
bootstrap intervals, and the data they came from."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    result_path, base_dir, refiner_dir = (Path(a) for a in argv)
    result = json.loads(result_path.read_text())
    pl, vl = result["point_level"], result["voxel_level"]
    for directory, variant in ((base_dir, "base"), (refiner_dir, "refined_n1")):
        card_path = directory / "config.json"
        card = json.loads(card_path.read_text())
        voxel = vl["variants"][variant]
        point = pl["variants"][variant]
        card["metrics"] = {
            **{k: voxel[k] for k in ("miou", "completion_iou", "precision", "recall", "per_class", "vru_iou")},
            "frames": len(vl["frames"]),
            "point_level": {
                "miou": point["miou"],
                "miou_95ci": pl["bootstrap"]["intervals"][variant]["miou"],
                "accuracy": point["accuracy"],
                "accuracy_95ci": pl["bootstrap"]["intervals"][variant]["accuracy"],
                "per_class": point["per_class"],
                "scans": len(pl["scans"]),
            },
            "units": "percent",
            "data": f"gssc realscans --split {result['split']}: the real SemanticKITTI sample "
            f"(semantickitti_sample_v1.0), sequences {', '.join(result['sequences'])}; voxel level on the "
            "accumulated targets of frames 000000 / 000005 within their known region (official semantics), "
            f"point level on its {len(pl['scans'])} labelled scans ({result_path})",
        }
        card_path.write_text(json.dumps(card, indent=2) + "\n")
        print(f"{card['name']}: voxel mIoU {voxel['miou']:.2f}, point mIoU {point['miou']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
