"""`gssc synth`: generate PS³-style synthetic pairs (procedural scene + HALO sweep) as a SemanticKITTI root."""

from __future__ import annotations

import argparse
import logging
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from tqdm import tqdm

from clients.errors import UsageError

log = logging.getLogger("gssc.synth")

from models.synthesis.pairs import GENERATOR_VERSION as GENERATOR_NAME  # noqa: E402


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic SSC pairs (complete scene + HALO sweep) in the SemanticKITTI layout",
        description=(
            "Writes <out>/sequences/XX/voxels/NNNNNN.{bin,label,invalid,occluded} (+ velodyne/labels). "
            "Scene i of --seed S is deterministic and independent of --scenes. Split names map to "
            "sequences: train -> 00..07,09,10; valid -> 08; test -> 11..21; or comma-separated ids; "
            "scene i goes to sequence seqs[i %% len(seqs)] as frame i."
        ),
    )
    p.add_argument("--scenes", type=int, required=True, help="number of scenes N (scene indices 0..N-1)")
    p.add_argument("--seed", type=int, required=True, help="dataset seed S (non-negative)")
    p.add_argument("--out", type=Path, required=True, help="output SemanticKITTI root")
    p.add_argument("--split-name", default="train", help="train | valid | test | NN[,NN...] (default train)")
    p.add_argument("--start", type=int, default=0, help="first scene index (default 0)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--overwrite", action="store_true", help="regenerate frames that already exist")
    p.add_argument("--ready-file", action="store_true", help="write <out>/READY when every scene is written")
    p.set_defaults(func=run)

    r = subparsers.add_parser(
        "synth-realism",
        help="compare synthetic HALO sweeps with real sweeps: occupied fraction and voxels per 2 m ring",
        description=(
            "Profiles every real voxels/*.bin under --real (SSC v1.0, shifted to v1.1) and --scenes "
            "synthetic sweeps of --seed; prints a markdown table, writes --png and --json."
        ),
    )
    r.add_argument("--scenes", type=int, default=48, help="synthetic scenes (default 48)")
    r.add_argument("--seed", type=int, default=2, help="synthetic seed (default 2, not a training seed)")
    r.add_argument(
        "--real",
        type=Path,
        default=None,
        help="real SemanticKITTI root (default ../shared/data/real/semantickitti_mini_v1.0)",
    )
    r.add_argument("--png", type=Path, default=None, help="write the plot here (e.g. docs/img/realism.png)")
    r.add_argument("--json", type=Path, default=None, help="write the numbers here")
    r.set_defaults(func=run_realism)

    q = subparsers.add_parser(
        "synth-pools",
        help="regenerate the training and validation pools of models/configs/pools.yaml and check their sha256",
        description="Generates every pool of the pools file that is missing or incomplete (the same as `gssc synth` "
        "with the pool's seed, scenes and split), then checks each pool's sha256 against the file. "
        "--record writes the measured sha256 into the file instead.",
    )
    q.add_argument("--pools", type=Path, default=POOLS_FILE, help="pools file (default models/configs/pools.yaml)")
    q.add_argument("--only", nargs="+", default=None, help="only these pools (by name)")
    q.add_argument("--verify", action="store_true", help="generate nothing; only check the sha256")
    q.add_argument("--record", action="store_true", help="write the measured sha256 into the pools file")
    q.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    q.set_defaults(func=run_pools)


POOLS_FILE = Path(__file__).resolve().parents[2] / "models" / "configs" / "pools.yaml"


def run_pools(args: argparse.Namespace) -> int:
    import yaml

    from models.synthesis.writer import pool_digest

    if not Path(args.pools).is_file():
        raise UsageError(f"--pools {args.pools}: no such file")
    spec = yaml.safe_load(Path(args.pools).read_text())
    if spec.get("generator") != GENERATOR_NAME:
        raise UsageError(f"{args.pools} describes generator {spec.get('generator')!r}; this code is {GENERATOR_NAME!r}")
    names = args.only or list(spec["pools"])
    unknown = sorted(set(names) - set(spec["pools"]))
    if unknown:
        raise UsageError(f"unknown pools {unknown}; known: {sorted(spec['pools'])}")
    repo = POOLS_FILE.parents[2]
    failed = []
    for name in names:
        pool = spec["pools"][name]
        out = Path(pool["out"]) if Path(pool["out"]).is_absolute() else repo / pool["out"]
        if not args.verify:
            run(
                argparse.Namespace(
                    scenes=int(pool["scenes"]),
                    seed=int(pool["seed"]),
                    out=out,
                    split_name=str(pool["split_name"]),
                    start=0,
                    workers=args.workers,
                    overwrite=False,
                    ready_file=True,
                )
            )
        try:
            digest = pool_digest(out, str(pool["split_name"]), int(pool["scenes"]))
        except FileNotFoundError as exc:  # --verify of a pool that was never generated, or only in part
            raise UsageError(str(exc)) from None
        expected = pool.get("sha256")
        status = "recorded" if args.record else ("ok" if digest == expected else "MISMATCH")
        print(f"{name}: {out} seed {pool['seed']} scenes {pool['scenes']}: sha256 {digest} {status}")
        if args.record:
            pool["sha256"] = digest
        elif digest != expected:
            failed.append(name)
    if args.record:
        text = Path(args.pools).read_text()
        for name in names:
            block_start = text.index(f"  {name}:\n")
            at = text.index("sha256:", block_start)
            end = text.index("\n", at)
            text = text[:at] + f"sha256: {spec['pools'][name]['sha256']}" + text[end:]
        Path(args.pools).write_text(text)
        print(f"wrote {args.pools}")
    if failed:
        print(f"sha256 mismatch: {failed} (a changed generator or a corrupted pool)")
        return 1
    return 0


def run_realism(args: argparse.Namespace) -> int:
    import json

    from models.synthesis.realism import CRITERION_FACTOR, CRITERION_RANGE_M, compare, plot

    real = args.real or Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "semantickitti_mini_v1.0"
    if not Path(real).is_dir():
        raise UsageError(f"real data root not found: {real} (pass --real)")
    report = compare(real, args.scenes, args.seed)
    print(report.markdown())
    bad = report.failing_rings()
    print(
        f"\nrings up to {CRITERION_RANGE_M:.0f} m outside a factor of {CRITERION_FACTOR:.0f}: "
        + (", ".join(f"{2 * r}-{2 * r + 2} m" for r in bad) if bad else "none")
    )
    if args.png:
        plot(report, args.png)
        log.info("wrote %s", args.png)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report.to_dict(), indent=2) + "\n")
        log.info("wrote %s", args.json)
    return 0 if not bad else 1


def _git_commit() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parents[2],
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _make_one(job: tuple[str, str, int, int]) -> int:
    from models.synthesis.pairs import generate_pair
    from models.synthesis.writer import frame_for, write_pair

    root, split_name, seed, index = job
    write_pair(frame_for(root, split_name, index), generate_pair(seed, index))
    return index


def run(args: argparse.Namespace) -> int:
    from models.synthesis.writer import frame_complete, frame_for, split_sequences, write_manifest

    if args.scenes < 1:
        raise UsageError("--scenes must be at least 1")
    if args.seed < 0 or args.start < 0:
        raise UsageError("--seed and --start must be non-negative")
    if args.workers < 1:
        raise UsageError("--workers must be at least 1")
    try:
        seqs = split_sequences(args.split_name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    log.info(
        "synth: %d scenes from index %d, seed %d -> %s (split %s: sequences %s)",
        args.scenes,
        args.start,
        args.seed,
        args.out,
        args.split_name,
        ",".join(seqs),
    )
    indices = range(args.start, args.start + args.scenes)
    todo = [i for i in indices if args.overwrite or not frame_complete(frame_for(args.out, args.split_name, i))]
    if len(todo) < args.scenes:
        log.info("%d of %d frames already exist and are kept", args.scenes - len(todo), args.scenes)
    try:
        write_manifest(
            args.out,
            {
                "generator": GENERATOR_NAME,
                "seed": args.seed,
                "split_name": args.split_name,
                "sequences": list(seqs),
                "scenes": args.start + args.scenes,
                "commit": _git_commit(),
                "z_convention": "v1.1",
            },
        )
    except ValueError as exc:
        if not args.overwrite:
            raise UsageError(str(exc)) from None
    (Path(args.out) / "READY").unlink(missing_ok=True)
    jobs = [(str(args.out), args.split_name, args.seed, i) for i in todo]
    t0 = time.perf_counter()
    with tqdm(total=len(jobs), desc="synth", unit="scene") as bar:
        if args.workers == 1:
            for job in jobs:
                _make_one(job)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=args.workers) as pool:
                for _ in pool.map(_make_one, jobs, chunksize=1):
                    bar.update()
    log.info("wrote %d scenes in %.1f s", len(jobs), time.perf_counter() - t0)
    if args.ready_file:
        (Path(args.out) / "READY").write_text(f"{args.start + args.scenes} scenes, seed {args.seed}\n")
    return 0
