"""Realism of synthetic sweeps against real ones: occupied-voxel fraction and occupied voxels per
range ring (horizontal distance of the voxel centre from the sensor, 2 m rings).

Comparison convention: the real ``voxels/*.bin`` of ``semantickitti_mini_v1.0`` are SSC v1.0 grids
(shifted one voxel up in z). They are shifted down to the v1.1 convention of the synthetic grids
(``g[:, :, :-1] = g10[:, :, 1:]``; v1.0 layer 0 is empty in every real frame, so nothing is lost).
The statistics here do not depend on z at all (a ring count sums whole columns), so the shift is
for consistency only. Both sides are the single-sweep input grids (the ``.bin`` files).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from models.semkitti import CLASS_NAMES, CLASS_VOXEL_COUNTS, GRID_SHAPE, SENSOR_VOXEL, VOXEL_SIZE_M, read_bits
from models.synthesis.filters import js_divergence

log = logging.getLogger(__name__)

RING_WIDTH_M: float = 2.0
MAX_RANGE_M: float = 52.0  # beyond the grid's 51.2 m forward extent nothing is left
CRITERION_RANGE_M: float = 40.0
CRITERION_FACTOR: float = 2.0


def ring_index(grid_shape: tuple[int, int, int] = GRID_SHAPE, ring_width_m: float = RING_WIDTH_M) -> np.ndarray:
    """int64 [X, Y]: the ring of every (x, y) column (horizontal distance of its centre from the sensor)."""
    x = (np.arange(grid_shape[0]) + 0.5 - SENSOR_VOXEL[0]) * VOXEL_SIZE_M
    y = (np.arange(grid_shape[1]) + 0.5 - SENSOR_VOXEL[1]) * VOXEL_SIZE_M
    dist = np.hypot(x[:, None], y[None, :])
    return np.floor(dist / ring_width_m).astype(np.int64)


def ring_profile(
    occupancy: np.ndarray, ring_width_m: float = RING_WIDTH_M, max_range_m: float = MAX_RANGE_M
) -> np.ndarray:
    """bool [X, Y, Z] -> float64 [R]: occupied voxels per ring, R = max_range_m / ring_width_m."""
    occupancy = np.asarray(occupancy, dtype=bool)
    n_rings = int(round(max_range_m / ring_width_m))
    rings = ring_index(occupancy.shape, ring_width_m)
    counts = np.bincount(rings.ravel(), weights=occupancy.sum(axis=2).ravel(), minlength=n_rings)
    return counts[:n_rings].astype(np.float64)


def v10_to_v11(grid: np.ndarray) -> np.ndarray:
    """Shift a v1.0 grid one voxel down in z (the top v1.1 layer stays empty)."""
    out = np.zeros_like(grid)
    out[:, :, :-1] = grid[:, :, 1:]
    return out


def real_sweeps(root: str | Path) -> list[tuple[str, np.ndarray]]:
    """Every ``sequences/*/voxels/*.bin`` under a v1.0 root -> [(key, bool grid in v1.1 convention)]."""
    paths = sorted(Path(root).glob("sequences/*/voxels/*.bin"))
    if not paths:
        raise FileNotFoundError(f"{root}: no sequences/*/voxels/*.bin frames found")
    return [(f"{p.parent.parent.name}/{p.stem}", v10_to_v11(read_bits(p))) for p in paths]


@dataclasses.dataclass
class RealismReport:
    """Per-ring statistics (``[R]`` float64 arrays) for the real and the synthetic sweeps."""

    ring_edges_m: np.ndarray  # [R + 1]
    real_mean: np.ndarray
    real_min: np.ndarray
    real_max: np.ndarray
    synthetic_mean: np.ndarray
    synthetic_min: np.ndarray
    synthetic_max: np.ndarray
    real_fraction: np.ndarray  # [n_real] occupied-voxel fraction of each real sweep
    synthetic_fraction: np.ndarray  # [n_synthetic]
    synthetic_scene_fraction: np.ndarray  # [n_synthetic] occupied fraction of the complete scenes
    real_keys: list[str]
    synthetic_seed: int
    synthetic_class_counts: np.ndarray  # [20] voxel counts of the complete synthetic scenes

    @property
    def ratio(self) -> np.ndarray:
        """synthetic mean / real mean per ring (nan where the real mean is 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.real_mean > 0, self.synthetic_mean / self.real_mean, np.nan)

    def criterion_rings(self, max_range_m: float = CRITERION_RANGE_M) -> np.ndarray:
        """bool [R]: rings that end at or before ``max_range_m``."""
        return self.ring_edges_m[1:] <= max_range_m + 1e-9

    def failing_rings(self, factor: float = CRITERION_FACTOR, max_range_m: float = CRITERION_RANGE_M) -> list[int]:
        """Rings up to ``max_range_m`` where synthetic and real means differ by more than ``factor``
        (a ring empty on both sides passes; empty on one side only fails)."""
        bad = []
        for r in np.nonzero(self.criterion_rings(max_range_m))[0]:
            a, b = self.real_mean[r], self.synthetic_mean[r]
            if a == 0 and b == 0:
                continue
            if a == 0 or b == 0 or not (1.0 / factor <= b / a <= factor):
                bad.append(int(r))
        return bad

    def to_dict(self) -> dict:
        rings = []
        for r in range(self.real_mean.size):
            ratio = self.ratio[r]
            rings.append(
                {
                    "ring_m": [float(self.ring_edges_m[r]), float(self.ring_edges_m[r + 1])],
                    "real_mean": float(self.real_mean[r]),
                    "real_min": float(self.real_min[r]),
                    "real_max": float(self.real_max[r]),
                    "synthetic_mean": float(self.synthetic_mean[r]),
                    "synthetic_min": float(self.synthetic_min[r]),
                    "synthetic_max": float(self.synthetic_max[r]),
                    "ratio": None if np.isnan(ratio) else float(ratio),
                }
            )
        return {
            "real_frames": self.real_keys,
            "synthetic_seed": self.synthetic_seed,
            "synthetic_scenes": int(self.synthetic_fraction.size),
            "occupied_fraction": {
                "real_mean": float(self.real_fraction.mean()),
                "synthetic_mean": float(self.synthetic_fraction.mean()),
                "synthetic_complete_scene_mean": float(self.synthetic_scene_fraction.mean()),
            },
            "rings": rings,
            "failing_rings_up_to_40m": self.failing_rings(),
            "class_frequency_percent_of_occupied": {
                name: {"synthetic": float(s), "spec": float(p)}
                for name, s, p in zip(CLASS_NAMES[1:], *self.class_shares())
            },
            "class_js_divergence": self.class_divergence(),
        }

    def class_shares(self) -> tuple[np.ndarray, np.ndarray]:
        """(synthetic, the training-set prior of docs/method.md, "Label map") percent of the occupied voxels
        per class 1..19."""
        syn = self.synthetic_class_counts[1:] / self.synthetic_class_counts[1:].sum()
        spec = CLASS_VOXEL_COUNTS[1:] / CLASS_VOXEL_COUNTS[1:].sum()
        return 100 * syn, 100 * spec

    def class_divergence(self) -> float:
        return js_divergence(self.synthetic_class_counts, CLASS_VOXEL_COUNTS)

    def markdown(self) -> str:
        lines = [
            f"Occupied-voxel fraction of one sweep: real {100 * self.real_fraction.mean():.3f} % "
            f"({len(self.real_keys)} frames), synthetic {100 * self.synthetic_fraction.mean():.3f} % "
            f"({self.synthetic_fraction.size} scenes, seed {self.synthetic_seed}); complete synthetic scenes "
            f"{100 * self.synthetic_scene_fraction.mean():.2f} %.",
            "",
            "| ring (m) | real mean | real min–max | synthetic mean | synthetic min–max | synthetic / real |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for r in range(self.real_mean.size):
            ratio = self.ratio[r]
            lines.append(
                f"| {self.ring_edges_m[r]:.0f}–{self.ring_edges_m[r + 1]:.0f} | {self.real_mean[r]:.0f} | "
                f"{self.real_min[r]:.0f}–{self.real_max[r]:.0f} | {self.synthetic_mean[r]:.0f} | "
                f"{self.synthetic_min[r]:.0f}–{self.synthetic_max[r]:.0f} | "
                f"{'–' if np.isnan(ratio) else f'{ratio:.2f}'} |"
            )
        syn, spec = self.class_shares()
        lines += [
            "",
            f"Class shares of the occupied voxels of the complete synthetic scenes vs the SemanticKITTI training "
            f"set's (docs/method.md, \"Label map\"; Jensen–Shannon "
            f"divergence {self.class_divergence():.3f}):",
            "",
            "| class | synthetic % | training set % | ratio |",
            "|---|---:|---:|---:|",
        ]
        for name, a, b in zip(CLASS_NAMES[1:], syn, spec):
            lines.append(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.2f} |")
        return "\n".join(lines)


def compare(real_root: str | Path, scenes: int, seed: int, progress: bool = True) -> RealismReport:
    """Profile every real sweep under ``real_root`` and ``scenes`` synthetic sweeps of ``seed``."""
    from models.synthesis.pairs import generate_sweep

    if scenes < 1:
        raise ValueError("need at least one synthetic scene")
    real = real_sweeps(real_root)
    real_prof = np.stack([ring_profile(g) for _, g in real])
    real_frac = np.array([g.mean() for _, g in real])
    syn_prof, syn_frac, scene_frac = [], [], []
    class_counts = np.zeros(20, dtype=np.float64)
    for i in tqdm(range(scenes), desc="realism", unit="scene", disable=not progress):
        labels, sweep = generate_sweep(seed, i)
        syn_prof.append(ring_profile(sweep))
        syn_frac.append(sweep.mean())
        scene_frac.append((labels > 0).mean())
        class_counts += np.bincount(labels.ravel(), minlength=20)[:20]
    syn_prof = np.stack(syn_prof)
    n_rings = real_prof.shape[1]
    return RealismReport(
        ring_edges_m=np.arange(n_rings + 1) * RING_WIDTH_M,
        real_mean=real_prof.mean(0),
        real_min=real_prof.min(0),
        real_max=real_prof.max(0),
        synthetic_mean=syn_prof.mean(0),
        synthetic_min=syn_prof.min(0),
        synthetic_max=syn_prof.max(0),
        real_fraction=real_frac,
        synthetic_fraction=np.asarray(syn_frac),
        synthetic_scene_fraction=np.asarray(scene_frac),
        real_keys=[k for k, _ in real],
        synthetic_seed=seed,
        synthetic_class_counts=class_counts,
    )


def plot(report: RealismReport, path: str | Path) -> None:
    """Write the ring-profile plot (real vs synthetic, min–max bands, the factor-2 band) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres = 0.5 * (report.ring_edges_m[:-1] + report.ring_edges_m[1:])
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    ax.fill_between(centres, report.real_min, report.real_max, color="tab:blue", alpha=0.15, step="mid")
    ax.fill_between(centres, report.synthetic_min, report.synthetic_max, color="tab:orange", alpha=0.15, step="mid")
    ax.step(
        centres,
        report.real_mean,
        where="mid",
        color="tab:blue",
        label=f"real sweeps, mean of {len(report.real_keys)} (band: min–max)",
    )
    ax.step(
        centres,
        report.synthetic_mean,
        where="mid",
        color="tab:orange",
        label=f"synthetic HALO sweeps, mean of {report.synthetic_fraction.size} (band: min–max)",
    )
    ax.set_ylabel("occupied voxels per 2 m ring")
    ax.set_title(
        f"Sweep occupancy over range: real {100 * report.real_fraction.mean():.2f} % vs synthetic "
        f"{100 * report.synthetic_fraction.mean():.2f} % of the grid"
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ratio = report.ratio
    ax2.axhspan(1 / CRITERION_FACTOR, CRITERION_FACTOR, color="tab:green", alpha=0.12, label="within a factor of 2")
    ax2.plot(centres, ratio, "o-", color="k", ms=3)
    ax2.axvline(CRITERION_RANGE_M, color="grey", ls="--", lw=0.8)
    ax2.set_yscale("log")
    ax2.set_ylim(0.25, 4)
    ax2.set_ylabel("synthetic / real")
    ax2.set_xlabel("horizontal range of the voxel centre (m)")
    ax2.legend(fontsize=8, loc="upper left")
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
