"""Benchmarks: frames per second of our worlds beside highway-env's ``intersection-v0``, and the
privileged expert's driving quality.

Run ``python -m experiments.bench`` (the speed sections) or ``--only world,detector``;
``--only boxes --locations 6 --frames 600`` prints the histogram of ground-truth boxes per frame
with the expert driving fresh towns and circuits;
``--only expert --minutes 20 --workers 2`` drives the expert, the expert through the PID and a
constant straight-fast driver for 20 simulated minutes each on urban and highway training
locations (:mod:`ocdrive_agents.quality`). Everything runs
pinned to one core; each figure is the median of ``--repeats`` timed runs, and the ratios compare
runs made side by side in the same process.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from ocdrive_agents.cli import Parser, number, positive_int, run_main
from ocdrive_agents.files import atomic_write_text
from ocdrive_env.spec import RECORDED_BOX_STREAMS, SCENE_ENV_IDS, SCENES
from ocdrive_agents.names import REFERENCE_DRIVERS
from ocdrive_env.spec import MAX_BOXES


def _pin_one_core() -> None:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    os.environ.setdefault("OMP_NUM_THREADS", "1")


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
"""``--clock``: wall-clock time, or this process's CPU time (steadier on a shared machine)."""
clock = time.perf_counter
"""The clock the frame rates are timed with (set from ``--clock``)."""


def _median_rate(fn, frames: int, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        t = clock()
        fn(frames)
        rates.append(frames / (clock() - t))
    return statistics.median(rates)


def bench_intersection_v0(frames: int, repeats: int) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("intersection-v0", config={"policy_frequency": 12, "simulation_frequency": 12})
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_veh = []

    def run(n):
        for _ in range(n):
            _, _, term, trunc, _ = env.step(int(rng.integers(3)))
            n_veh.append(len(env.unwrapped.road.vehicles))
            if term or trunc:
                env.reset()

    fps = _median_rate(run, frames, repeats)
    return {"fps": fps, "mean_vehicles": float(np.mean(n_veh))}


def bench_world(scene: str, frames: int, repeats: int) -> dict:
    from ocdrive_env.config import WorldConfig
    from ocdrive_env.control import PIDController
    from ocdrive_env.locations import parse_location
    from ocdrive_env.world.sim import World

    cfg = WorldConfig(scene=scene)
    w = World(cfg, parse_location(scene, "test-0"))
    w.reset(seed=0)
    pid = PIDController(cfg.speed_limit)

    def run(n):
        for _ in range(n):
            # keep to the lane: the same cheap lane-keeping as a user's scripted driver
            lane, s, lat, h = w.nearest_lane()
            err = (h - w.ego.heading + np.pi) % (2 * np.pi) - np.pi
            act = 3 * (0 if err > 0.05 else 2 if err < -0.05 else 1) + 1
            w.step(*pid(act, w.ego.speed, w.ego.yaw_rate))

    fps = _median_rate(run, frames, repeats)
    agents = len(w.traffic) + (len(w.pedestrians) if w.pedestrians is not None else 0)
    return {"fps": fps, "vehicles": len(w.traffic), "agents": agents}


def bench_render(frames: int, repeats: int) -> dict:
    """Camera render time on a real urban frame with many agents in view, and the camera's own
    synthetic 40-agent scene."""
    from ocdrive_env.sensors.camera import Camera
    from experiments.bench_render import benchmark_render
    from ocdrive_env.config import WorldConfig
    from ocdrive_env.locations import parse_location
    from ocdrive_env.world.sim import World

    synth = benchmark_render(n_frames=frames)
    w = World(WorldConfig(scene="urban", n_vehicles=60, n_pedestrians=60), parse_location("urban", "test-0"))
    w.reset(seed=0)
    cam = Camera(w.scene)
    times, in_view = [], []
    for _ in range(repeats):
        for _ in range(frames):
            t = time.perf_counter()
            f = cam.render(w.ego.x, w.ego.y, w.ego.heading, w.agents(), w.time_of_day_h)
            times.append(time.perf_counter() - t)
            in_view.append(len(f.boxes))
            w.step(0.0, 0.0, 1.0)
    ms = synth["median_ms"] if isinstance(synth, dict) and "median_ms" in synth else float("nan")
    return {"synthetic_40_agents_ms": ms, "urban_ms": 1e3 * statistics.median(times),
            "urban_mean_boxes": float(np.mean(in_view)), **bench_render_dense(frames, repeats)}


DENSE_LOCATION = "test-2"
"""The town of the dense render figure (a busy centre: many parked cars, crowds, lights)."""


def bench_render_dense(frames: int, repeats: int) -> dict:
    """Camera render time of dense urban frames: the default world (every parked car, pedestrian
    and light) at :data:`DENSE_LOCATION`, the expert driving; each of ``frames`` recorded frames
    is rendered ``repeats`` times, CPU time (``time.process_time``, so that a loaded machine
    does not count). Returns the median and 90th percentile ms and the mean boxes per frame."""
    from ocdrive_env.config import WorldConfig
    from ocdrive_env.expert import Expert
    from ocdrive_env.locations import parse_location
    from ocdrive_env.sensors.camera import Camera
    from ocdrive_env.world.sim import World

    w = World(WorldConfig(scene="urban"), parse_location("urban", DENSE_LOCATION))
    w.reset(seed=0)
    expert = Expert()
    expert.reset(w, 0)
    states = []
    for _ in range(frames):
        w.step(*expert.command(w))
        states.append((w.ego.x, w.ego.y, w.ego.heading, w.agents(), w.time_of_day_h))
    cam = Camera(w.scene)
    cam.render(*states[0])          # the ground textures of the first pose
    times, boxes = [], []
    for _ in range(repeats):
        for st in states:
            t = time.process_time()
            f = cam.render(*st)
            times.append(time.process_time() - t)
            boxes.append(len(f.boxes))
    return {"dense_ms": 1e3 * statistics.median(times), "dense_p90_ms": 1e3 * float(np.percentile(times, 90)),
            "dense_mean_boxes": float(np.mean(boxes)), "dense_agents": len(states[-1][3])}


def bench_env(frames: int, repeats: int) -> dict:
    import gymnasium as gym
    import ocdrive_env  # noqa: F401

    out = {}
    for env_id in (SCENE_ENV_IDS[s] for s in SCENES):
        for boxes in RECORDED_BOX_STREAMS:
            env = gym.make(env_id, boxes=boxes, location="test-0", episode_s=3600)
            env.reset(seed=0)
            rng = np.random.default_rng(0)

            def run(n):
                for _ in range(n):
                    env.step(int(rng.choice([3, 3, 3, 4, 0, 6])))

            out[f"{env_id}/{boxes}"] = _median_rate(run, frames, repeats)
    return out


def bench_env_town(frames: int, repeats: int) -> dict:
    """Frames/s of the urban env's ``step`` alone (gt and noisy boxes) with the expert driving
    test-0, so that every timed frame is a town frame (the random actions of :func:`bench_env`
    leave the town within a minute, after which frames show nothing); the expert's own time is
    not counted. Per run: ``frames`` steps; the median of ``repeats`` runs."""
    import gymnasium as gym
    import ocdrive_env  # noqa: F401
    from ocdrive_env.expert import Expert

    out = {}
    for boxes in RECORDED_BOX_STREAMS:
        env = gym.make(SCENE_ENV_IDS["urban"], boxes=boxes, location="test-0", episode_s=3600)
        env.reset(seed=0)
        expert = Expert()
        expert.reset(env, 0)
        rates = []
        for _ in range(repeats):
            spent = 0.0
            for _ in range(frames):
                action = expert.label(env)
                t = clock()
                env.step(action)
                spent += clock() - t
            rates.append(frames / spent)
        out[f"{SCENE_ENV_IDS['urban']}/{boxes}, expert"] = statistics.median(rates)
    return out


def bench_detector_on_env(frames: int) -> dict:
    """Recall and precision of the noisy detector against ground truth on real env frames."""
    import gymnasium as gym
    import ocdrive_env  # noqa: F401
    from ocdrive_env.sensors.detector import NoisyDetector
    from ocdrive_env.sensors.detector_eval import evaluate, format_table

    gts, dets = [], []
    for env_id in (SCENE_ENV_IDS[s] for s in SCENES):
        env = gym.make(env_id, location="test-1", episode_s=3600)
        det = NoisyDetector(seed=0)
        env.reset(seed=1)
        for t in range(frames):
            env.step(3 if t % 30 else 4)
            g = env.unwrapped.ground_truth()
            dets.append(det.detect(g["boxes"], g["ids"], g["class"], g["visible_fraction"], (96, 160)))
            gts.append({"boxes": g["boxes"], "box_class": g["class"], "visible_fraction": g["visible_fraction"]})
    res = evaluate(gts, dets)
    return {"table": format_table(res), "result": res}


FRESH_SEED_BASE = 50_000
"""The boxes section drives fresh towns and circuits ``FRESH_SEED_BASE + k`` (outside the training
and test seeds)."""
BOX_BINS = 16
"""Histogram bins of the boxes section: 0, 1, ..., 15 boxes, and 16 or more."""


def bench_boxes(scene: str, locations: int, frames: int) -> dict:
    """Ground-truth boxes per frame (every box of the camera, not only the first ``MAX_BOXES``) of
    the expert driving ``locations`` fresh locations for ``frames`` frames each, through the env
    with the camera. Returns the histogram ``counts`` (``BOX_BINS`` + 1 bins, the last one
    open), the ``median``, the share of frames with more than 10 boxes and the mean boxes per
    class."""
    import gymnasium as gym
    import ocdrive_env  # noqa: F401
    from ocdrive_env.expert import Expert

    per_frame, per_class = [], []
    for k in range(locations):
        env = gym.make(SCENE_ENV_IDS[scene], location=FRESH_SEED_BASE + k, episode_s=3600)
        expert = Expert()
        env.reset(seed=k)
        expert.reset(env, k)
        for _ in range(frames):
            _, _, term, trunc, info = env.step(expert.label(env))
            g = info["gt_boxes"]
            cls = np.asarray(g["class"][g["mask"]], np.int64)
            per_frame.append(len(cls))
            per_class.append(np.bincount(cls, minlength=3)[:3])
            if term or trunc:
                break
        env.close()
    n = np.array(per_frame)
    counts = np.bincount(np.minimum(n, BOX_BINS), minlength=BOX_BINS + 1)
    return {"frames": int(len(n)), "counts": counts.tolist(), "median": float(np.median(n)),
            "share_over_10": float(np.mean(n > 10)), "mean": float(n.mean()),
            "mean_per_class": np.mean(per_class, axis=0).tolist()}


def _quality_job(job):
    from ocdrive_agents.evaluation.quality import measure

    scene, driver, minutes, seed = job
    return measure(scene, driver, minutes, seed=seed)


def bench_expert(minutes: float, workers: int, seed: int = 0) -> list:
    from ocdrive_agents.workers import start_pool

    jobs = [(scene, drv, minutes, seed) for scene in SCENES for drv in REFERENCE_DRIVERS]
    if workers > 1:
        with start_pool(workers) as pool:
            return pool.map(_quality_job, jobs, chunksize=1)
    return [_quality_job(j) for j in jobs]


def bench_train(data: Path | None, epochs: int = 2, recipe: str = "paper") -> dict:
    """Training frames/s of every model from a real on-disk dataset (read into memory once, as
    ``ocdrive_agents.train`` does) beside the same model's forward+backward+Adam frames/s on
    batches of the same dataset already held as torch tensors, in the same process. Batch 128,
    96x160, with the levers of training recipe ``recipe``. ``ratio_with_load`` charges the
    one-off read to a 3-epoch run."""
    import tempfile

    import torch

    from ocdrive_agents.data.collect import Settings, collect
    from ocdrive_agents.data.dataset import open_dataset
    from ocdrive_agents.names import MODEL_NAMES
    from ocdrive_agents.policies import build_model
    from ocdrive_agents.training.config import recipe as recipe_levers
    from ocdrive_agents.training.objective import batch_tensors, model_inputs, row_losses
    from ocdrive_agents.training.train import InMemoryFrames, TrainConfig, select_frames, train

    tmp = Path(tempfile.mkdtemp(prefix="ocdrive-bench-"))
    if data is None:
        data = tmp / "urban"
        collect(Settings(env_id=SCENE_ENV_IDS["urban"], frames=6000, seed=0, episode_s=30.0), data, n_workers=2,
                quiet=True)
    out = {"data": str(data), "threads": torch.get_num_threads()}
    ds = open_dataset(data)
    levers = recipe_levers(recipe)
    cfg0 = TrainConfig(model="sparse", **levers)
    out["recipe"] = recipe
    tr, _, _ = select_frames(ds, cfg0)
    store = InMemoryFrames(ds, tr[:128 * 16], "gt", extra=cfg0.extra_fields())
    tensors = [batch_tensors(b, "gt", command=cfg0.command_mode != "none", soft=cfg0.soft_lateral)
               for b in store.batches(np.arange(store.n), 128)]
    for name in MODEL_NAMES:
        cfg = TrainConfig(model=name, epochs=epochs, **levers)
        model = build_model(cfg.model_config(ds.manifest["image_size"]))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)

        def steps(n_rounds=1):
            for _ in range(n_rounds):
                for t in tensors:
                    out_t = model(t.image, t.boxes, t.mask, **model_inputs(t))
                    loss = row_losses(out_t, t, speed_loss=cfg.speed_loss).mean()
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()

        steps()   # warm-up
        rates = []
        for _ in range(3):
            t = time.perf_counter()
            steps()
            rates.append(sum(len(x.label) for x in tensors) / (time.perf_counter() - t))
        pure = statistics.median(rates)
        s = train(cfg, data, tmp / f"run-{name}", progress=False,
                  echo=lambda *a: None)
        n = s["split"]["train_frames"]
        with_load = 3 * n / (3 * n / s["step_frames_per_s"] + s["load_seconds"])   # a 3-epoch run
        out[name] = {"pure_fps": pure, "train_fps": s["step_frames_per_s"], "ratio": s["step_frames_per_s"] / pure,
                     "load_s": s["load_seconds"], "train_frames": n, "fps_3_epochs_with_load": with_load,
                     "ratio_with_load": with_load / pure, "run_fps_with_validation": s["frames_per_s"]}
    return out


def bench_rollout(minutes: float = 1.0, checkpoint: Path | None = None) -> dict:
    """Closed-loop frames/s on one core (torch 1 thread): sim + camera + model inference through the
    intervention protocol, urban test-0, for the sparse model (a trained checkpoint if given, else
    freshly initialised weights: the cost does not depend on them) and for the expert."""
    import torch

    from ocdrive_agents.drivers import PolicyDriver
    from ocdrive_agents.evaluation.protocol import Protocol, run_rollout
    from ocdrive_agents.policies import build_model, load_checkpoint
    from ocdrive_env.expert import Expert

    torch.set_num_threads(1)
    net = load_checkpoint(checkpoint)[0] if checkpoint else build_model("sparse")
    out = {}
    for name, agent in (("sparse", PolicyDriver(net)), ("expert", Expert())):
        rates = []
        for rep in range(3):
            t = time.perf_counter()
            r = run_rollout(agent, "urban", "test-0", "gt", rep, Protocol(rollouts=1, minutes=minutes))
            rates.append(r["frames"] / (time.perf_counter() - t))
        out[name] = {"fps": statistics.median(rates), "frames_intervened_last": r["frames_intervened"]}
    return out


# ------------------------------------------------------------------------------ the sections
def _world_section(args, results: dict) -> None:
    ref = bench_intersection_v0(min(args.frames, 300), args.repeats)
    urban = bench_world("urban", args.frames, args.repeats)
    hw = bench_world("highway", args.frames, args.repeats)
    results["world"] = {"intersection-v0": ref, "urban": urban, "highway": hw}
    print("World step at 12 Hz, one core (median of %d runs)" % args.repeats)
    print(f"  {'world':<18}{'agents':>8}{'frames/s':>11}{'vs intersection-v0':>21}")
    print(f"  {'intersection-v0':<18}{ref['mean_vehicles']:>8.0f}{ref['fps']:>11.0f}{1.0:>20.1f}x")
    for name, r in (("OCDrive urban", urban), ("OCDrive highway", hw)):
        print(f"  {name:<18}{r['agents']:>8d}{r['fps']:>11.0f}{r['fps'] / ref['fps']:>20.1f}x")


def _render_section(args, results: dict) -> None:
    r = bench_render(min(args.frames, 300), args.repeats)
    results["render"] = r
    print("\nCamera render, 96x160, one core (median ms per frame)")
    print(f"  synthetic scene, 40 agents in view: {r['synthetic_40_agents_ms']:.2f} ms")
    print(f"  urban test-0, 60 vehicles + 60 pedestrians ({r['urban_mean_boxes']:.1f} boxes/frame): "
          f"{r['urban_ms']:.2f} ms")
    print(f"  dense urban {DENSE_LOCATION}, default world ({r['dense_agents']} agents, expert driving, "
          f"{r['dense_mean_boxes']:.1f} boxes/frame): {r['dense_ms']:.2f} ms CPU (90th percentile "
          f"{r['dense_p90_ms']:.2f} ms)")


def _env_section(args, results: dict) -> None:
    ref = results.get("world", {}).get("intersection-v0") or bench_intersection_v0(min(args.frames, 300), args.repeats)
    r = {**bench_env(args.frames, args.repeats), **bench_env_town(args.frames, args.repeats)}
    results["env"] = {"intersection-v0": ref["fps"], **r}
    print("\nFull env.step with camera and boxes, one core (median frames/s)")
    print(f"  {'env':<38}{'frames/s':>10}{'vs intersection-v0':>21}")
    print(f"  {'intersection-v0 (Kinematics)':<38}{ref['fps']:>10.0f}{1.0:>20.1f}x")
    for k, v in r.items():
        print(f"  {k:<38}{v:>10.0f}{v / ref['fps']:>20.1f}x")
    print("  (the rows without 'expert' drive random actions that leave the town within a minute;"
          " the expert rows time town frames only)")


def _boxes_section(args, results: dict) -> None:
    results["boxes"] = {}
    print(f"\nGround-truth boxes per frame, the expert on {args.locations} fresh locations x "
          f"{args.frames} frames (all boxes; the observation keeps the first {MAX_BOXES})")
    print("  " + " " * 9 + "".join(f"{k:>5d}" for k in range(BOX_BINS)) + f"{str(BOX_BINS) + '+':>5}"
          + f"{'median':>8}{'>10':>7}{'veh/ped/light':>16}")
    for scene in SCENES:
        r = bench_boxes(scene, args.locations, args.frames)
        results["boxes"][scene] = r
        share = [100.0 * c / max(r["frames"], 1) for c in r["counts"]]
        print(f"  {scene:<9}" + "".join(f"{s:>4.0f}%" for s in share) + f"{r['median']:>8.1f}"
              f"{100 * r['share_over_10']:>6.0f}%" + "{:>16}".format("/".join(f"{m:.1f}" for m in r["mean_per_class"])))


def _detector_section(args, results: dict) -> None:
    r = bench_detector_on_env(min(args.frames, 600))
    results["detector"] = r["result"]
    print("\nNoisy detector vs ground truth on env frames (urban + highway test-1, IoU 0.5)")
    print(r["table"])


def _expert_section(args, results: dict) -> None:
    from ocdrive_agents.evaluation.quality import format_quality

    rows = bench_expert(args.minutes, args.workers)
    results["expert"] = [q.to_dict() for q in rows]
    print(f"\nDriving quality on training locations, {args.minutes:g} simulated minutes per row "
          "(episodes of 120 s; stuck = no progress for 15 s / 60 s)")
    print(format_quality(rows))


def _train_section(args, results: dict) -> None:
    r = bench_train(args.data, recipe=args.recipe)
    results["train"] = r
    print(f"\nBehavioural cloning, recipe {args.recipe}, batch 128, 96x160, {r['threads']} torch threads "
          "(frames/s; ratio = from disk / in-memory tensors)")
    print(f"  {'model':<16}{'in memory':>10}{'from disk':>10}{'ratio':>7}{'3 epochs+read':>15}{'ratio':>7}")
    for name, v in r.items():
        if isinstance(v, dict):
            print(f"  {name:<16}{v['pure_fps']:>10.0f}{v['train_fps']:>10.0f}{v['ratio']:>7.2f}"
                  f"{v['fps_3_epochs_with_load']:>15.0f}{v['ratio_with_load']:>7.2f}")


def _rollout_section(args, results: dict) -> None:
    r = bench_rollout(checkpoint=args.checkpoint)
    results["rollout"] = r
    print("\nClosed loop on one core, urban test-0, sim + camera + agent + intervention protocol (median of 3 "
          "one-minute rollouts)")
    for name, v in r.items():
        print(f"  {name:<10}{v['fps']:>8.0f} frames/s")


SECTIONS = {"world": _world_section, "render": _render_section, "env": _env_section, "boxes": _boxes_section,
            "detector": _detector_section,
            "expert": _expert_section, "train": _train_section, "rollout": _rollout_section}
"""The sections, in the order they run; each adds its figures to the results and prints them."""


# ------------------------------------------------------------------------------ the CLI
def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.bench", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="world,render,env,detector",
                    help="comma-separated sections among world, render, env, boxes, detector, expert, train, rollout "
                         "(default: the four world speed sections)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="rollout section: a sparse checkpoint to drive (default: fresh weights)")
    ap.add_argument("--data", type=Path, default=None,
                    help="train section: dataset to train from (default: collect a 6000-frame urban one)")
    ap.add_argument("--recipe", choices=("paper", "drive"), default="paper",
                    help="train section: the training recipe (ocdrive_agents.train --recipe; default paper)")
    ap.add_argument("--minutes", type=number(0.0, 1e6, "minutes", low_open=True), default=20.0,
                    help="expert section: simulated minutes per driver and scene (default 20)")
    ap.add_argument("--workers", type=positive_int, default=1,
                    help="expert section: processes driving in parallel (default 1)")
    ap.add_argument("--locations", type=positive_int, default=6,
                    help="boxes section: fresh locations per scene, each driven for --frames frames (default 6)")
    ap.add_argument("--frames", type=positive_int, default=600, help="frames per timed run (default 600)")
    ap.add_argument("--repeats", type=positive_int, default=3,
                    help="timed runs per figure; the median is reported (default 3)")
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="wall",
                    help="time the frame rates by the wall clock or by this process's CPU time (cpu: steadier "
                         "beside other jobs; default wall)")
    ap.add_argument("--out", type=Path, default=None, help="also write the figures as JSON here")
    return ap


def _run(args) -> int:
    global clock
    clock = CLOCKS[args.clock]
    sections = set(args.only.split(","))
    if not {"expert", "train"} & sections:   # rollout: one core, as the target says
        _pin_one_core()
    results: dict = {}
    for name, section in SECTIONS.items():
        if name in sections:
            section(args, results)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(results, indent=2, default=float))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, _run)


if __name__ == "__main__":
    raise SystemExit(main())
