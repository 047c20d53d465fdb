"""Helpers shared by the batch-refinement tests: a small dataset in the SemanticKITTI layout built
from the real sweeps in ../shared/data/real, base predictions for it, and a tiny refiner checkpoint.

The tiny refiner has random weights: it exercises the real pipeline end to end, it is not a model."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np

from models.semkitti import GRID_SHAPE, TRAIN_TO_RAW, read_bits

TEST_SEQUENCES = [f"{i:02d}" for i in range(11, 22)]
REAL_SWEEPS = ("08/000000", "08/000005", "08/000010", "08/000015", "08/000020", "08/000025")


def make_dataset(mini_root: Path, root: Path, layout: dict[str, int]) -> list[str]:
    """Copy real sweeps into ``root/sequences/<seq>/voxels/NNNNNN.bin``; ``layout`` = {seq: frames}.
    Returns the frame keys ``XX/NNNNNN`` in order."""
    keys, source = [], iter(REAL_SWEEPS * 4)
    for seq, count in layout.items():
        vdir = root / "sequences" / seq / "voxels"
        vdir.mkdir(parents=True, exist_ok=True)
        for i in range(count):
            src_seq, src_id = next(source).split("/")
            shutil.copyfile(mini_root / "sequences" / src_seq / "voxels" / f"{src_id}.bin", vdir / f"{5 * i:06d}.bin")
            keys.append(f"{seq}/{5 * i:06d}")
    return keys


def base_prediction_for(occupancy: np.ndarray) -> np.ndarray:
    """A deterministic stand-in base prediction (uint16 raw ids): occupied voxels become road below
    z = 4, building above, and car in a block in front of the sensor. Inputs for the refiner only."""
    train = np.zeros(GRID_SHAPE, dtype=np.uint8)
    z = np.arange(GRID_SHAPE[2])[None, None, :]
    train[occupancy & (z < 4)] = 9
    train[occupancy & (z >= 4)] = 13
    block = np.zeros(GRID_SHAPE, dtype=bool)
    block[40:60, 120:136, 3:8] = True
    train[block & occupancy] = 1
    return TRAIN_TO_RAW[train]


def make_base_predictions(dataset: Path, root: Path, keys: list[str]) -> None:
    for key in keys:
        seq, fid = key.split("/")
        occ = read_bits(dataset / "sequences" / seq / "voxels" / f"{fid}.bin")
        out = root / "sequences" / seq / "predictions" / f"{fid}.label"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(base_prediction_for(occ).tobytes())


def make_tiny_refiner(directory: Path, seed: int = 0) -> Path:
    """Save a tiny S2D2 denoiser (one level, width 2) with seeded RANDOM weights as a checkpoint
    directory of a model repository. Full grid: the SemanticKITTI files are 256 x 256 x 32."""
    import torch

    from models.checkpoints import ModelCard, build_architecture, save_checkpoint
    from models.schedulers import DiffusionSchedule
    from models.semkitti import CLASS_NAMES

    torch.manual_seed(seed)
    config = {
        "base_channels": 2,
        "channel_mult": [1],
        "time_emb_dim": 4,
        "num_groups": 1,
        "num_mid_blocks": 0,
        "lidar_channels": [2, 2],
        "lidar_out_channels": 2,
    }
    module = build_architecture("s2d2", config)
    save_checkpoint(
        directory,
        module,
        ModelCard(
            name=directory.name,
            kind="refiner",
            architecture="s2d2",
            config=config,
            grid=GRID_SHAPE,
            class_names=list(CLASS_NAMES),
            schedule=DiffusionSchedule().to_dict(),  # as the trainer writes it
            notes="random weights for tests; not a trained model",
        ),
    )
    return directory


def validator_problems(zip_path: Path, expected: dict[str, list[str]]) -> list[str]:
    """The validator's rules (docs/method.md, "Grid and files"): explicit entries sequences/,
    sequences/11/..21/ and each predictions/; one 4,194,304-byte file per test frame; nothing else but an
    optional description.txt."""
    problems = []
    with zipfile.ZipFile(zip_path) as zf:
        infos = {i.filename: i for i in zf.infolist()}
    dirs = (
        ["sequences/"]
        + [f"sequences/{s}/" for s in TEST_SEQUENCES]
        + [f"sequences/{s}/predictions/" for s in TEST_SEQUENCES]
    )
    for d in dirs:
        if d not in infos or not infos[d].filename.endswith("/"):
            problems.append(f"no directory entry {d}")
    files = {f"sequences/{s}/predictions/{f}.label" for s, ids in expected.items() for f in ids}
    for name in files:
        if name not in infos:
            problems.append(f"missing {name}")
        elif infos[name].file_size != 4_194_304:
            problems.append(f"size {name}")
    for name in infos:
        if name not in files and name not in dirs and name != "description.txt":
            problems.append(f"extra {name}")
    return problems
