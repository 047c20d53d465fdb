"""How well a cold server prices requests: the compute budget's price against the worker time measured.

Starts ``gssc serve`` (a real uvicorn process on loopback; default: the bundled ``models/zoo`` and its
``deployment.json``, the service's default execution path), reads the step, conditioning and base
times it measured after warm-up (its ``priced`` log line: the cold server's prices, which the 422
of the compute budget and a cold server's ``Retry-After`` use), then sends real sweeps (08/000000,
256 x 256 x 32) one at a time, every configuration of ``--steps`` x ``--tta`` once a round, the
rounds interleaved so that each configuration meets the same machine. For each answer, the worker
time (base + bev + refiner + tta, from Server-Timing) is set against two prices from the same
warm-up measurements:

- ``price``: the service's, ``base + views x (conditioning + steps x step)``;
- ``per_step``: each step priced with its share of the warm-up's conditioning, ``base + views x steps
  x (step + conditioning / warm-up steps)``; the warm-up runs one step (two on a compiling path),
  so this counts a view's conditioning in every step.

Reports per configuration the median ratio price / measured with its range over the rounds, writes
JSON, Markdown and a PNG (price against measured, both formulas, the line of equality).

    .venv/bin/python deploy/price_accuracy.py [--repository DIR] [--rounds 3] [--out docs/results/price]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "deploy"))

from local_server import LocalServer, ServerFailed  # noqa: E402

WORKER_STAGES = ("base", "bev", "refiner", "tta")
PRICED = (
    r"priced {}: ([\d.]+) ms a refiner step, ([\d.]+) ms a view's conditioning, (\S+) base ([\d.]+) ms "
    r"\(the faster of \d+ warm runs of steps=(\d+)\)"
)


def warm_up_prices(log: str, refiner: str) -> re.Match | None:
    """The ``priced`` line of ``refiner`` in a server log, or of the refiner it was priced as."""
    like = re.search(rf"priced {re.escape(refiner)} as (\S+) ", log)
    return re.search(PRICED.format(re.escape(like.group(1) if like else refiner)), log)


def machine_line() -> str:
    from clients.bench import client_machine

    machine = client_machine()
    return f"{machine['processor']}, {machine['cpu_count']} logical, flags {' '.join(machine['cpu_flags'])}"


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    measured = [r["measured_s"] for r in rows]
    ax.scatter(measured, [r["price_s"] for r in rows], label="price: base + views x (conditioning + steps x step)")
    ax.scatter(measured, [r["per_step_s"] for r in rows], marker="x", label="conditioning counted in every step")
    top = max(max(measured), max(r["per_step_s"] for r in rows)) * 1.1
    ax.plot([0, top], [0, top], color="grey", linewidth=1, label="price = measured")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("worker time measured (s)")
    ax.set_ylabel("price from the warm-up (s)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repository", default=None, help="model repository (default: bundled models/zoo)")
    parser.add_argument("--execution-path", default=None, help="GSSC_EXECUTION_PATH (default: the service's)")
    parser.add_argument("--steps", default="1,2,4", help="step counts, comma-separated")
    parser.add_argument("--tta", default="none,d4", help="TTA modes, comma-separated")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--ready-timeout-s", type=float, default=900.0)
    parser.add_argument("--out", default="docs/results/price")
    args = parser.parse_args(argv)

    import httpx
    from tqdm import tqdm

    from clients.client import GSSCClient
    from models.fidelity import real_scene
    from models.geometry import d4_elements
    from service.batching import ComputeBudget

    _, occupancy = real_scene(REPO.parent / "shared" / "data" / "real" / "semantickitti_mini_v1.0", "08", "000000")
    settings = {"GSSC_MAX_REQUEST_COST": "100000"}  # measure every configuration, whatever its price
    if args.repository:
        settings["GSSC_MODEL_REPOSITORY"] = str(Path(args.repository).resolve())
    if args.execution_path:
        settings["GSSC_EXECUTION_PATH"] = args.execution_path
    configs = [(int(s), t) for t in args.tta.split(",") for s in args.steps.split(",")]
    with LocalServer(settings, "price") as server:
        try:
            ready_s = server.wait_ready(args.ready_timeout_s)
        except ServerFailed as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        rows = []
        client = GSSCClient(server.url, max_retries=0, timeout_s=3600.0)
        refiner = client.complete(occupancy=occupancy, steps=1).model  # the default; transport and routes warm
        found = warm_up_prices(server.log(), refiner)
        if not found:
            print(f"error: no 'priced' line for {refiner} in {server.log_path}", file=sys.stderr)
            return 1
        base = found.group(3)
        step_s, cond_s, base_s = (float(found.group(i)) / 1000 for i in (1, 2, 4))
        warm_steps = int(found.group(5))
        budget = ComputeBudget(math.inf)  # the service's own prices, from its warm-up's times
        budget.step_s[refiner], budget.cond_s[refiner], budget.base_s[base] = step_s, cond_s, base_s
        described = httpx.get(f"{server.url}/v1/models", timeout=30).json()["models"]
        path = next(m.get("execution_path") for m in described if m["name"] == refiner)
        print(
            f"ready after {ready_s:.1f} s; {refiner} on {path}: step {1000 * step_s:.1f} ms, conditioning "
            f"{1000 * cond_s:.1f} ms a view, base {base} {1000 * base_s:.1f} ms",
            flush=True,
        )
        with client:
            bar = tqdm(total=args.rounds * len(configs), desc="requests", unit="req")
            for round_ in range(args.rounds):
                for steps, tta in configs:
                    views = len(d4_elements(tta))
                    result = client.complete(occupancy=occupancy, steps=steps, tta=tta)
                    measured = sum(float(result.timings_s.get(k, 0.0)) for k in WORKER_STAGES)
                    rows.append(
                        {
                            "round": round_,
                            "steps": steps,
                            "tta": tta,
                            "measured_s": measured,
                            "price_s": budget.price(refiner, base, steps, views),
                            "per_step_s": base_s + views * steps * (step_s + cond_s / warm_steps),
                            "wall_s": result.latency_s,
                        }
                    )
                    bar.update(1)
            bar.close()
    summary = []
    for steps, tta in configs:
        mine = [r for r in rows if r["steps"] == steps and r["tta"] == tta]
        entry = {"steps": steps, "tta": tta, "rounds": len(mine)}
        entry["measured_s_median"] = statistics.median(r["measured_s"] for r in mine)
        for key in ("price", "per_step"):
            ratios = [r[f"{key}_s"] / r["measured_s"] for r in mine]
            entry[f"{key}_over_measured"] = {
                "median": statistics.median(ratios),
                "min": min(ratios),
                "max": max(ratios),
            }
        summary.append(entry)
    machine = machine_line()
    when = time.strftime("%Y-%m-%d", time.gmtime())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {
        "command": "deploy/price_accuracy.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date": when,
        "machine": machine,
        "refiner": refiner,
        "base": base,
        "execution_path": path,
        "warm_up_steps": warm_steps,
        "priced_ms": {"step": 1000 * step_s, "conditioning": 1000 * cond_s, "base": 1000 * base_s},
        "ready_s": ready_s,
        "grid": [256, 256, 32],
        "scene": "semantickitti_mini_v1.0 08/000000",
        "summary": summary,
        "requests": rows,
    }
    (out / "price.json").write_text(json.dumps(record, indent=2) + "\n")
    lines = [
        f"# Cold-server prices against the worker time ({when})",
        "",
        f"`{record['command']}` on {machine}: {refiner} on `{path}` with {base}, a real sweep at 256 x 256 x 32; "
        f"warm-up prices: step {1000 * step_s:.1f} ms, conditioning {1000 * cond_s:.1f} ms a view, base "
        f"{1000 * base_s:.1f} ms. Ratios price / measured: median (min-max) over {args.rounds} interleaved rounds.",
        "",
        "| steps | TTA | measured (s, median) | price / measured | conditioning in every step / measured |",
        "|---:|---|---:|---|---|",
    ]
    for e in summary:
        p, q = e["price_over_measured"], e["per_step_over_measured"]
        lines.append(
            f"| {e['steps']} | {e['tta']} | {e['measured_s_median']:.2f} | {p['median']:.2f} ({p['min']:.2f}-"
            f"{p['max']:.2f}) | {q['median']:.2f} ({q['min']:.2f}-{q['max']:.2f}) |"
        )
    (out / "price.md").write_text("\n".join(lines) + "\n")
    plot(rows, out / "price.png", f"{refiner} on {path} with {base}, 256 x 256 x 32\n{machine}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
