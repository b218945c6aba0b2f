"""The Ray backend end to end on a cluster: the same seeded commands run on this machine's process
pool and on a running Ray cluster, their folders compared, with the node every Ray task ran on.

    python -m experiments.ray_cluster --address 127.0.0.1:6390 --work /tmp/ocdrive-ray-demo \\
        --out experiments/results/scale-out

runs, one after the other, in this process (each through the ``main`` that ``python -m`` calls):

* ``dagger``: ``python -m ocdrive_agents.dagger`` (the sparse model in the town, 2 rounds of 240
  frames, a 1-rollout evaluation of each round on the 6 held-out towns), local then
  ``--backend ray --ray-address ADDR``;
* ``paper``: ``python -m experiments.paper --scale tiny`` (every stage), local then on Ray;

and compares each pair with :func:`experiments.same_results.differences` (the same files,
datasets and weights byte for byte, the same JSON but for timings, paths and command lines).
It writes ``<out>/ray_cluster.json`` (the cluster's nodes, each run's command, wall time and
differences, and where each Ray task ran: :func:`ocdrive_agents.backends.placements`) and
``<out>/ray_cluster.md`` (the same as tables) after each pair; ``--only`` makes some pairs again
and keeps the others' records. The exit code is 1 when a pair differs or the Ray tasks did not
use every node, 130 after Ctrl-C. ``experiments/ray_cluster.sh`` starts the cluster of the recorded
run (a head and a second node on this machine, on 127.0.0.1), runs this and stops the cluster.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

DAGGER = ["--model", "sparse", "--env", "OCDrive-Urban-v0", "--rounds", "2", "--frames-per-round", "240",
          "--round0-frames", "240", "--episode-s", "10", "--image-size", "48x80", "--epochs", "1",
          "--eval-rollouts", "1", "--eval-minutes", "0.1", "--seed", "3", "--quiet"]
"""The DAgger run: small, but every part of a round (collection, training, evaluation) with tasks."""
PAPER = ["--scale", "tiny", "--quiet"]
"""The study: the tiny scale, every stage."""


def _commands(work: Path, address: str, workers: int) -> dict[str, tuple[str, list[str], list[str]]]:
    """name -> (module, local argv, Ray argv)."""
    ray = ["--backend", "ray", "--ray-address", address]
    w = ["--workers", str(workers)]
    return {
        "dagger": ("ocdrive_agents.dagger", [*DAGGER, *w, "--out", str(work / "dagger-local")],
                   [*DAGGER, *w, *ray, "--out", str(work / "dagger-ray")]),
        "paper": ("experiments.paper", [*PAPER, *w, "--work", str(work / "paper-local")],
                  [*PAPER, *w, *ray, "--work", str(work / "paper-ray")]),
    }


def _main_of(module: str):
    if module == "experiments.paper":
        from experiments.paper import main
    else:
        from ocdrive_agents.dagger import main
    return main


def _nodes(ray) -> list[dict]:
    return [{"node_id": n["NodeID"], "ip": n["NodeManagerAddress"], "node_manager_port": n["NodeManagerPort"],
             "object_manager_port": n.get("ObjectManagerPort"), "cpus": n["Resources"].get("CPU", 0),
             "alive": n["Alive"], "head": "node:__internal_head__" in n["Resources"]}
            for n in ray.nodes()]


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _table(report: dict) -> str:
    lines = [f"# Ray end to end: {len(report['nodes'])} nodes at {report['address']}", "",
             f"commit {report['commit']}, {report['host']}, {report['cpus']} CPU(s), started {report['started']}", "",
             "| node | head | IP | node manager port | object manager port | CPUs |", "|---|---|---|---|---|---|"]
    for n in report["nodes"]:
        lines.append(f"| `{n['node_id'][:12]}` | {'yes' if n['head'] else 'no'} | {n['ip']} | "
                     f"{n['node_manager_port']} | {n['object_manager_port']} | {n['cpus']:g} |")
    lines += ["", "| run | local wall s | Ray wall s | Ray tasks | tasks per node | differences |", "|---|---|---|---|---|---|"]
    for name, r in report["runs"].items():
        per = ", ".join(f"`{k[:12]}` {v}" for k, v in sorted(r["tasks_per_node"].items()))
        lines.append(f"| {name} | {r['local_wall_s']:.0f} | {r['ray_wall_s']:.0f} | {r['ray_tasks']} | {per} | "
                     f"{len(r['differences']) or 'none'} |")
    for name, r in report["runs"].items():
        lines += ["", f"## {name}", "", "```", f"python -m {r['module']} {' '.join(r['local'])}",
                  f"python -m {r['module']} {' '.join(r['ray'])}", "```", "",
                  "tasks per function and node: " + "; ".join(f"{t} on `{n[:12]}`: {k}" for (t, n), k in
                                                              sorted(Counter((p["task"], p["node_id"]) for p in
                                                                             r["placements"]).items()))]
        lines += [f"- {d}" for d in r["differences"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.ray_cluster", description=__doc__.split("\n\n")[0])
    ap.add_argument("--address", required=True, help="the running Ray cluster (host:port of its head)")
    ap.add_argument("--work", type=Path, required=True, help="where the runs go (emptied first)")
    ap.add_argument("--out", type=Path, required=True, help="where ray_cluster.json and ray_cluster.md go")
    ap.add_argument("--workers", type=int, default=2, help="processes (local) and tasks in flight (Ray); default 2")
    ap.add_argument("--only", default="dagger,paper", help="comma-separated runs (dagger, paper); default both")
    args = ap.parse_args(argv)

    from experiments.same_results import differences
    from ocdrive_agents import backends

    work, only = args.work.absolute(), args.only.split(",")
    ray = backends.connect(backends.Backend("ray", args.address), args.workers)
    report = {"address": args.address, "commit": _git_commit(), "host": platform.node(), "cpus": os.cpu_count(),
              "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "nodes": _nodes(ray), "runs": {}}
    args.out.mkdir(parents=True, exist_ok=True)
    kept = args.out / "ray_cluster.json"
    if kept.exists():                  # the runs not made again now are kept, with when they were made
        report["runs"] = {k: v for k, v in json.loads(kept.read_text())["runs"].items() if k not in only}
    ok = True
    for name, (module, local, on_ray) in _commands(work, args.address, args.workers).items():
        if name not in only:
            continue
        for folder in (work / f"{name}-local", work / f"{name}-ray"):
            if folder.exists():
                shutil.rmtree(folder)
        main_ = _main_of(module)
        t0 = time.perf_counter()
        rc_local = main_(local)
        t1 = time.perf_counter()
        first = len(backends.placements())
        rc_ray = main_(on_ray)
        t2 = time.perf_counter()
        placed = [vars(p) for p in backends.placements()[first:]]
        a, b = Path(local[local.index("--out" if "--out" in local else "--work") + 1]), \
            Path(on_ray[on_ray.index("--out" if "--out" in on_ray else "--work") + 1])
        diffs = differences(a, b, limit=50) if rc_local == rc_ray == 0 else [f"exit codes {rc_local} and {rc_ray}"]
        per_node = Counter(p["node_id"] for p in placed)
        report["runs"][name] = {"module": module, "local": local, "ray": on_ray, "local_wall_s": round(t1 - t0, 1),
                                "ray_wall_s": round(t2 - t1, 1), "ray_tasks": len(placed),
                                "tasks_per_node": dict(per_node), "differences": diffs,
                                "finished": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "nodes": report["nodes"],
                                "placements": placed}
        ok = ok and not diffs and len(per_node) == len([n for n in report["nodes"] if n["alive"]])
        print(f"{name}: local {t1 - t0:.0f} s, Ray {t2 - t1:.0f} s, {len(placed)} Ray tasks on "
              f"{len(per_node)} node(s) {dict(per_node)}, {len(diffs)} difference(s)", flush=True)
        for d in diffs:
            print(f"  {d}")
        kept.write_text(json.dumps(report, indent=1) + "\n")          # after every run
        (args.out / "ray_cluster.md").write_text(_table(report))
        print(f"wrote {kept} and {args.out / 'ray_cluster.md'}", flush=True)
        if 130 in (rc_local, rc_ray):
            return 130
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
