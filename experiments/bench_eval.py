"""Closed-loop evaluation speed, one-at-a-time against batched: ``python -m experiments.bench_eval``.

Drives the same starts (``--starts`` rollouts of ``--minutes`` on the town's held-out locations,
the default protocol) with a shipped model in this process, on one core (``OMP_NUM_THREADS=1``,
torch one thread), in several ways, alternating within each of ``--repeats`` rounds:

* ``before``: the driver as it was before batching, one forward pass of one frame per frame
  (:class:`OneFrame`, kept here to measure against), one rollout after the other;
* ``batch 1``: today's :class:`~ocdrive_agents.drivers.PolicyDriver` one rollout after the other
  (each forward pass padded to :data:`~ocdrive_agents.drivers.FORWARD_ROWS` rows);
* ``batch N``: N rollouts driven together (:func:`~ocdrive_agents.evaluation.protocol.run_rollouts`),
  one forward pass of up to ``FORWARD_ROWS`` frames per frame.

Prints, per way, the median over rounds of frames per CPU second of this process (env creation and
reset included: what a worker spends on a rollout), its ratio to ``before``'s median and the median
of the ratios within each round (the two ways timed side by side), and whether its records are
those of ``batch 1`` (they must be: the same bits for any batch). ``--profile`` first prints
where a frame's time goes (env step: world and camera; the policy's forward pass; the expert's
take-overs; the protocol's hooks), before, one rollout at a time and batched. ``--invariance``
instead measures whether the models' forward pass is batch-invariant on this CPU (what the
batching's exactness rests on). ``--json PATH`` writes the figures.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from ocdrive_agents.cli import Parser, positive_int  # noqa: E402


class OneFrame:
    """The policy driver before batching (``PolicyDriver.act`` until issue 31): one forward pass of
    the frame alone, at batch 1, the head's gathering path. Its actions differ from a padded
    pass's now and then (logits ~1e-6 apart), so its records are not today's."""

    action_mode = "discrete"

    def __init__(self, model) -> None:
        import torch

        self.model, self.torch, self.last = model.eval(), torch, None

    def reset(self, env, seed=None) -> None:
        self.last = None

    def act(self, obs, env) -> int:
        t = self.torch
        command = obs.get("command")
        with t.no_grad():
            out = self.model(t.from_numpy(obs["image"][None]), t.from_numpy(obs["boxes"][None]),
                             t.from_numpy(obs["box_mask"][None].astype(np.bool_)), speed=t.from_numpy(obs["speed"][None]),
                             command=None if command is None else t.from_numpy(np.asarray(command)[None]))
        self.last = out
        return int(out.logits[0].argmax())


def _starts(n: int) -> list[tuple[str, int]]:
    return [(f"test-{i % 4}", 100 + i) for i in range(n)]


def _drive(way: str, model, starts, protocol) -> tuple[float, list[dict]]:
    """CPU seconds of this process and the records of driving ``starts`` in ``way``."""
    from ocdrive_agents.drivers import PolicyDriver
    from ocdrive_agents.evaluation.protocol import run_rollout, run_rollouts

    t = time.process_time()
    if way == "before":
        agent = OneFrame(model)
        recs = [run_rollout(agent, "urban", loc, "gt", seed, protocol) for loc, seed in starts]
    else:
        n = int(way.split()[1])
        agent, recs = PolicyDriver(model), []
        for lo in range(0, len(starts), n):
            group = starts[lo:lo + n]
            recs += run_rollouts([agent] + [agent.twin() for _ in group[1:]], "urban", group, "gt", protocol)
    return time.process_time() - t, recs


class _Timer:
    """CPU time of named calls (a crude profile that adds no overhead to what it does not time)."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}

    def wrap(self, owner, name: str, label: str):
        real = getattr(owner, name)

        def timed(*a, **k):
            t = time.process_time()
            try:
                return real(*a, **k)
            finally:
                self.s[label] = self.s.get(label, 0.0) + time.process_time() - t
        setattr(owner, name, timed)
        return real


def profile(model, starts, protocol) -> dict:
    """Where a frame's CPU time goes: before, one rollout at a time and batched (``FORWARD_ROWS``)."""
    from ocdrive_agents.drivers import FORWARD_ROWS, PolicyDriver
    from ocdrive_agents.evaluation import protocol as proto
    from ocdrive_env.envs import OCDriveEnv
    from ocdrive_env.expert import Expert

    out = {}
    for way in ("before", "batch 1", f"batch {FORWARD_ROWS}"):
        timer = _Timer()
        saved = [(OneFrame, "act", timer.wrap(OneFrame, "act", "policy forward")),
                 (OCDriveEnv, "step", timer.wrap(OCDriveEnv, "step", "env step (world + camera)")),
                 (OCDriveEnv, "reset", timer.wrap(OCDriveEnv, "reset", "env reset")),
                 (PolicyDriver, "_act", timer.wrap(PolicyDriver, "_act", "policy forward")),
                 (Expert, "act", timer.wrap(Expert, "act", "expert (take-overs)")),
                 (proto.Intervener, "stepped", timer.wrap(proto.Intervener, "stepped", "intervener (clocks)"))]
        try:
            total, recs = _drive(way, model, starts, protocol)
        finally:
            for owner, name, real in saved:
                setattr(owner, name, real)
        frames = sum(r["frames"] for r in recs)
        parts = {k: v / frames * 1e3 for k, v in timer.s.items()}
        parts["rest (loop, hooks, PID)"] = total / frames * 1e3 - sum(parts.values())
        out[way] = {"ms_per_frame": total / frames * 1e3, "parts_ms": parts,
                    "frames_intervened": sum(r["frames_intervened"] for r in recs), "frames": frames}
    return out


def _frames(n_per_start: int = 36) -> list[dict]:
    """Observations of the town as the shipped models see them (96 x 160, GT boxes): the expert
    driving four held-out starts."""
    from ocdrive_env.envs import OCDriveEnv
    from ocdrive_env.expert import Expert

    out = []
    for i in range(4):
        env = OCDriveEnv(scene="urban", location=f"test-{i}", boxes="gt", action_mode="continuous")
        obs, _ = env.reset(seed=7 + i)
        expert = Expert()
        expert.reset(env, seed=7 + i)
        for _ in range(n_per_start):
            obs, *_ = env.step(np.asarray(expert.act(obs, env), np.float32))
            out.append({k: np.array(v) for k, v in obs.items()})
        env.close()
    return out


def invariance(rows: tuple[int, ...] = (2, 4, 8, 16), trials: int = 3, seed: int = 0) -> dict:
    """Is a forward pass batch-invariant, per shipped town model? ``batch 1 vs 8``: frames whose
    logits alone (the pass of before) are not ``torch.equal`` to theirs in a batch of 8 (the
    gathering head). ``rows R``: at the fixed shape of R rows (the fixed-shape head, what
    ``PolicyDriver`` runs), frames whose row differs between slot 0 beside zero padding and a
    random slot beside random other frames (``trials`` each)."""
    import copy

    import torch

    from ocdrive_agents.drivers import load_agent
    from ocdrive_agents.names import MODEL_NAMES

    frames, rng = _frames(), np.random.default_rng(seed)
    zero = {k: np.zeros_like(v) for k, v in frames[0].items()}
    out: dict = {"frames": len(frames)}
    for name in MODEL_NAMES:
        driver = load_agent(name, None, "urban", "gt")
        m, row = driver.model, {}
        gather = copy.copy(m.head)
        gather.fixed_shape = False

        def logits(obs, head, n):
            image, boxes, mask, speed, command = driver._inputs(obs, n)
            x, _ = m.encode(image, torch.from_numpy(boxes), torch.from_numpy(mask), speed, head=head, command=command)
            return m.action_logits(x, command)

        with torch.no_grad():
            differ, worst = 0, 0.0
            for lo in range(0, len(frames) - 7, 8):
                big = logits(frames[lo:lo + 8], gather, 8)
                for j in range(8):
                    one = logits(frames[lo + j:lo + j + 1], gather, 1)[0]
                    if not torch.equal(one, big[j]):
                        differ, worst = differ + 1, max(worst, float((one - big[j]).abs().max()))
            row["batch 1 vs 8"] = {"differ": differ, "of": len(frames) // 8 * 8, "max_abs": worst}
            for r in rows:
                bad = n = 0
                for f in frames[::5]:
                    ref = logits([f] + [zero] * (r - 1), driver.head, r)[0]
                    for _ in range(trials):
                        j = int(rng.integers(r))
                        batch = [frames[int(i)] for i in rng.integers(len(frames), size=r)]
                        batch[j] = f
                        n, bad = n + 1, bad + (not torch.equal(logits(batch, driver.head, r)[j], ref))
                row[f"rows {r}"] = {"differ": bad, "of": n}
        out[name] = row
    return out


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="python -m experiments.bench_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="sparse", help="shipped town model (default sparse)")
    ap.add_argument("--starts", type=positive_int, default=8, help="rollouts per way and round (default 8)")
    ap.add_argument("--minutes", type=float, default=1.0, help="simulated minutes per rollout (default 1)")
    ap.add_argument("--repeats", type=positive_int, default=5, help="rounds; medians over them (default 5)")
    ap.add_argument("--batches", default="4,8", help="batch sizes to time besides 1 (default 4,8)")
    ap.add_argument("--profile", action="store_true", help="first print where a frame's time goes")
    ap.add_argument("--invariance", action="store_true",
                    help="only measure whether the shipped models' forward pass is batch-invariant (batch 1 vs 8; "
                         "at fixed shapes of 2, 4, 8, 16 rows, across slots and neighbours) and stop")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    import torch

    from ocdrive_agents.drivers import load_agent
    from ocdrive_agents.evaluation.protocol import Protocol

    torch.set_num_threads(1)
    if args.invariance:
        doc = invariance()
        print(f"frames whose logits differ (torch.equal), of {doc['frames']} town frames, one thread:")
        for name, row in doc.items():
            if name != "frames":
                print(f"  {name:16s} " + "  ".join(f"{k}: {v['differ']}/{v['of']}" for k, v in row.items())
                      + f"  (batch 1 vs 8 by up to {row['batch 1 vs 8']['max_abs']:.1e})")
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(doc, indent=1))
        return 0
    model = load_agent(args.model, None, "urban", "gt").model
    protocol, starts = Protocol(rollouts=1, minutes=args.minutes), _starts(args.starts)
    doc: dict = {"model": f"urban-{args.model}-gt (shipped)", "starts": args.starts, "minutes": args.minutes,
                 "repeats": args.repeats, "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                 "load_average": os.getloadavg()}
    _drive("batch 1", model, starts[:1], Protocol(rollouts=1, minutes=0.05))      # warm: imports, kernels
    if args.profile:
        doc["profile"] = profile(model, starts, protocol)
        for way, p in doc["profile"].items():
            print(f"{way}: {p['ms_per_frame']:.2f} ms of CPU per frame ({p['frames_intervened']} of {p['frames']} "
                  "frames taken over)")
            for k, v in p["parts_ms"].items():
                print(f"  {k:28s} {v:6.3f} ms  {v / p['ms_per_frame']:5.1%}")
    ways = ["before", "batch 1"] + [f"batch {int(b)}" for b in args.batches.split(",") if b.strip()]
    cpu: dict[str, list[float]] = {w: [] for w in ways}
    records: dict[str, list[dict]] = {}
    for rep in range(args.repeats):
        for way in ways if rep % 2 == 0 else ways[::-1]:
            s, recs = _drive(way, model, starts, protocol)
            cpu[way].append(sum(r["frames"] for r in recs) / s)
            records[way] = recs
    base = statistics.median(cpu["before"])
    paired = {w: statistics.median(a / b for a, b in zip(cpu[w], cpu["before"])) for w in ways}
    print(f"closed-loop frames per CPU second, one core, {args.starts} rollouts x {args.minutes:g} min of "
          f"urban-{args.model}-gt, medians of {args.repeats} (load average {doc['load_average'][0]:.1f})")
    print(f"  {'way':10s} {'frames/s':>9s} {'vs before':>10s} {'per round':>10s}  records")
    doc["ways"] = {}
    for way in ways:
        fps = statistics.median(cpu[way])
        same = "same as batch 1" if records[way] == records["batch 1"] else "DIFFER from batch 1"
        if way == "before":
            n = sum(a == b for a, b in zip(records[way], records["batch 1"]))
            same = f"{n} of {len(starts)} as batch 1's (batch-1 kernels)"
        print(f"  {way:10s} {fps:9.0f} {fps / base:9.2f}x {paired[way]:9.2f}x  {same}")
        doc["ways"][way] = {"frames_per_cpu_s": fps, "runs": cpu[way], "vs_before": fps / base,
                            "vs_before_per_round": paired[way], "records": same}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
