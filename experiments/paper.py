"""The paper's whole study in one command: ``python -m experiments.paper --scale small``.

Stages (each one resumable; a rerun of the same command skips what is finished):

1. **collect**: expert demonstrations with noise injection on training locations, urban and
   highway (``ocdrive_agents.collect``), plus urban frames from the held-out towns for the
   offline test set;
2. **train**: the six models on each scene, once on ground-truth boxes and once on the noisy
   detector's boxes (``ocdrive_agents.train``, the paper's optimiser);
3. **evaluate**: every model, the expert and the expert through the PID on the 8 held-out
   locations (6 towns, 2 highway circuits) under the intervention protocol, with the boxes the
   model was trained on (``ocdrive_agents.rollout``);
4. **offline**: the Table I study (900-way future speeds over data fractions, tested on the
   held-out towns; ``ocdrive_agents.offline``), and **dagger**: a short DAgger comparison of the
   sparse model and the baseline in the town (``ocdrive_agents.dagger``);
5. **report**: ``<out>/results.md`` (tables with 95% intervals beside the paper's numbers where
   the paper prints numbers, and a check of each of the paper's claims), ``results.json``,
   ``main_table.csv`` and every figure (Figs. 4-8 shapes, Table I, DAgger).

Scales (see :data:`SCALES`): ``tiny`` is a smoke run of a few minutes (the tests run it),
``small`` fits about an hour on a 2-core CPU, ``paper`` is the paper's protocol (1.6 M frames,
3 epochs at batch 128, 10 rollouts x 10 minutes per location) for a GPU machine (``--device cuda``).

Intermediate data, runs and evaluations go to ``--work`` (default ``runs/paper-<scale>``), one
log per stage to ``<work>/logs/<stage>.log``; the results to ``--out`` (default
``experiments/results/<scale>``). ``--ship`` copies the trained weights into the package
(``ocdrive_agents/checkpoints``), where ``python -m ocdrive_agents.rollout`` finds them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ocdrive_env.errors import OCDriveError

SCENES = ("urban", "highway")
ENV_IDS = {"urban": "OCDrive-Urban-v0", "highway": "OCDrive-Highway-v0"}
MODELS = ("baseline", "pixel_attention", "dense", "sparse", "sparse_concat", "heuristic")
LABELS = {"baseline": "baseline", "pixel_attention": "pixel attention", "dense": "dense object",
          "sparse": "sparse object", "sparse_concat": "sparse object concat", "heuristic": "heuristic selector",
          "expert": "expert", "expert-pid": "expert through PID"}
OBJECT_CENTRIC = ("dense", "sparse", "sparse_concat", "heuristic")
OBJECT_AGNOSTIC = ("baseline", "pixel_attention")
REFERENCE = ("expert", "expert-pid")
DAGGER_MODELS = ("sparse", "baseline")
BOXES = ("gt", "noisy")
ROOT = Path(__file__).resolve().parent.parent

#: The paper's Table I (test cross-entropy on real dash-cam data), by model, per data fraction.
PAPER_TABLE_I = {
    "baseline": (2.52, 2.40, 2.29, 1.94, 1.80),
    "pixel_attention": (2.70, 2.33, 2.15, 1.96, 1.84),
    "dense": (2.34, 2.24, 2.07, 2.06, 2.01),
    "heuristic": (2.48, 2.39, 2.31, 2.13, 2.10),
    "sparse": (2.31, 2.23, 2.19, 2.07, 2.10),
    "sparse_concat": (2.37, 2.31, 2.04, 1.93, 1.82),
}
PAPER_FRACTIONS = (0.05, 0.1, 0.25, 0.5, 1.0)


@dataclass(frozen=True)
class Scale:
    """What one scale of the study runs. Frame rates are 12 Hz."""

    name: str
    frames: dict                     # scene -> demonstration frames
    episode_s: float                 # demonstration episode length
    test_frames: int                 # urban frames from the held-out towns (offline test set)
    epochs: int
    rollouts: int                    # per held-out location
    minutes: float                   # per rollout
    fractions: tuple
    offline_epochs: int
    dagger_rounds: int
    dagger_frames: int               # per round
    dagger_round_epochs: int
    dagger_eval_minutes: float
    dagger_eval_rollouts: int = 1
    video: tuple = ("sparse", "pixel_attention")   # models whose rollouts save frames (Figs. 4/8)
    maps: tuple = ("expert", "baseline", "pixel_attention", "sparse")  # panels of Fig. 7 (GT boxes)

    def describe(self) -> str:
        return (f"{self.frames['urban']:,} urban + {self.frames['highway']:,} highway demonstration frames "
                f"({self.episode_s:g} s episodes, noise injection), {self.epochs} epochs at batch 128; "
                f"{self.rollouts} rollout(s) x {self.minutes:g} min on each of the 8 held-out locations; "
                f"offline: fractions {', '.join(f'{f:g}' for f in self.fractions)} x {self.offline_epochs} epochs, "
                f"tested on {self.test_frames:,} frames from the held-out towns; DAgger: {self.dagger_rounds} "
                f"round(s) of {self.dagger_frames:,} frames, {self.dagger_round_epochs} epoch(s) each, evaluated "
                f"{self.dagger_eval_rollouts} x {self.dagger_eval_minutes:g} min per held-out town")


SCALES = {
    "tiny": Scale("tiny", frames={"urban": 480, "highway": 360}, episode_s=20.0, test_frames=240, epochs=1,
                  rollouts=1, minutes=0.1, fractions=(0.5, 1.0), offline_epochs=1, dagger_rounds=1,
                  dagger_frames=240, dagger_round_epochs=1, dagger_eval_minutes=0.1),
    "small": Scale("small", frames={"urban": 20000, "highway": 10000}, episode_s=60.0, test_frames=4000, epochs=3,
                   rollouts=2, minutes=1.5, fractions=PAPER_FRACTIONS, offline_epochs=3, dagger_rounds=2,
                   dagger_frames=3000, dagger_round_epochs=1, dagger_eval_minutes=1.5),
    "paper": Scale("paper", frames={"urban": 800_000, "highway": 800_000}, episode_s=120.0, test_frames=50_000,
                   epochs=3, rollouts=10, minutes=10.0, fractions=PAPER_FRACTIONS, offline_epochs=3,
                   dagger_rounds=5, dagger_frames=50_000, dagger_round_epochs=1, dagger_eval_minutes=10.0,
                   dagger_eval_rollouts=3),
}


class StudyError(OCDriveError):
    """The study cannot start or go on; the message says what to do."""


# ============================================================================ the task list
@dataclass
class Task:
    key: str                  # unique, e.g. "train/urban-sparse-gt"
    stage: str                # collect | train | evaluate | offline | dagger | report
    cost: float               # estimated seconds on a 2-core CPU (weights the progress bar)
    run: object = field(repr=False, default=None)


class Study:
    def __init__(self, scale: Scale, work: Path, out: Path, workers: int, device: str, seed: int = 0,
                 ship: bool = False) -> None:
        self.s, self.work, self.out = scale, Path(work), Path(out)
        self.workers, self.device, self.seed, self.ship = workers, device, seed, ship
        self.state_path = self.work / "study.json"
        self.state = self._load_state()

    # ------------------------------------------------------------------ paths
    def data(self, name: str) -> Path:
        return self.work / "data" / name

    def run_dir(self, scene: str, model: str, boxes: str) -> Path:
        return self.work / "runs" / f"{scene}-{model}-{boxes}"

    def eval_dir(self, agent: str, boxes: str) -> Path:
        return self.work / "eval" / f"{agent}-{boxes}"

    # ------------------------------------------------------------------ state
    def _settings(self) -> dict:
        return {"scale": asdict(self.s), "seed": self.seed}

    def _load_state(self) -> dict:
        if self.state_path.exists():
            try:
                st = json.loads(self.state_path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise StudyError(f"{self.state_path} is unreadable ({exc}); delete it to redo the bookkeeping "
                                 "(finished data and runs are reused)") from None
            if json.loads(json.dumps(self._settings())) != st.get("settings"):
                raise StudyError(f"{self.work} holds a study with other settings; pass another --work, or "
                                 "--overwrite to start again there")
            return st
        return {"settings": self._settings(), "tasks": {}}

    def _save_state(self) -> None:
        self.work.mkdir(parents=True, exist_ok=True)
        tmp = self.state_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.state, indent=1))
        os.replace(tmp, self.state_path)

    # ------------------------------------------------------------------ tasks
    def tasks(self) -> list[Task]:
        s, t = self.s, []
        for scene in SCENES:
            n = s.frames[scene]
            t.append(Task(f"collect/{scene}", "collect", n / 230, lambda sc=scene, n=n: self._collect(sc, n, "train")))
        t.append(Task("collect/urban-test", "collect", s.test_frames / 230,
                      lambda: self._collect("urban", s.test_frames, "test")))
        for scene in SCENES:
            for boxes in BOXES:
                for model in MODELS:
                    cost = 4 + 0.9 * s.frames[scene] * s.epochs / 1400
                    t.append(Task(f"train/{scene}-{model}-{boxes}", "train", cost,
                                  lambda sc=scene, m=model, b=boxes: self._train(sc, m, b)))
        per_eval = 8 * s.rollouts * s.minutes * 60 * 12 / (150 * min(self.workers, 2)) + 6
        for agent in REFERENCE:
            t.append(Task(f"evaluate/{agent}-gt", "evaluate", per_eval, lambda a=agent: self._evaluate(a, "gt")))
        for boxes in BOXES:
            for model in MODELS:
                t.append(Task(f"evaluate/{model}-{boxes}", "evaluate", per_eval * 1.1,
                              lambda m=model, b=boxes: self._evaluate(m, b)))
        off = 6 * (4 * len(s.fractions) + 0.9 * sum(s.fractions) * s.frames["urban"] * s.offline_epochs / 1400)
        t.append(Task("offline/urban", "offline", off, self._offline))
        for model in DAGGER_MODELS:
            r = s.dagger_rounds
            cost = r * (s.dagger_frames / 120 + 8 + (s.frames["urban"] + r * s.dagger_frames) * s.dagger_round_epochs / 1400) \
                + (r + 1) * 6 * s.dagger_eval_rollouts * s.dagger_eval_minutes * 60 * 12 / 300
            t.append(Task(f"dagger/{model}", "dagger", cost, lambda m=model: self._dagger(m)))
        t.append(Task("report", "report", 30, self._report))
        return t

    def run(self, only: set[str] | None = None) -> dict:
        from tqdm import tqdm

        tasks = self.tasks()
        todo = [x for x in tasks if not self.state["tasks"].get(x.key, {}).get("done") or x.stage == "report"]
        if only:
            todo = [x for x in todo if x.stage in only]
        (self.work / "logs").mkdir(parents=True, exist_ok=True)
        total = sum(x.cost for x in todo)
        # one bar for the whole study, weighted by each task's estimated seconds
        bar = tqdm(total=max(round(total), 1), unit="s (est.)", desc=f"study {self.s.name}", dynamic_ncols=True,
                   file=sys.stderr)
        try:
            for task in todo:
                bar.set_description(f"{self.s.name}: {task.key}")
                t0 = time.perf_counter()
                log_path = self.work / "logs" / f"{task.stage}.log"
                with open(log_path, "a", buffering=1) as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                    print(f"\n==== {task.key}  ({time.strftime('%Y-%m-%d %H:%M:%S')})", flush=True)
                    try:
                        task.run()
                    except (OCDriveError, OSError, ValueError) as exc:
                        print(f"error: {exc}", flush=True)
                        raise StudyError(f"{task.key} failed: {exc} (log: {log_path}); fix it and run the same "
                                         "command again to continue") from None
                    except Exception as exc:                  # a bug: its traceback goes to the stage log
                        import traceback

                        traceback.print_exc(file=log)
                        raise StudyError(f"{task.key} failed with {type(exc).__name__}: {exc} (traceback in "
                                         f"{log_path}); finished tasks are kept") from None
                wall = time.perf_counter() - t0
                self.state["tasks"][task.key] = {"done": True, "stage": task.stage, "wall_s": round(wall, 2),
                                                 "estimate_s": round(task.cost, 1)}
                self._save_state()
                bar.update(round(task.cost))
        finally:
            bar.close()
            self.close()
        return self.state

    # ------------------------------------------------------------------ stage 1
    def _collect(self, scene: str, frames: int, locations: str) -> None:
        from ocdrive_agents.data.collect import Settings, collect
        from ocdrive_agents.data.dataset import MANIFEST_NAME, read_manifest

        name = scene if locations == "train" else f"{scene}-test"
        out = self.data(name)
        seed = self.seed if locations == "train" else self.seed + 1
        settings = Settings(env_id=ENV_IDS[scene], frames=frames, seed=seed, episode_s=self.s.episode_s,
                            locations=locations)
        if (out / MANIFEST_NAME).exists() and read_manifest(out).get("complete"):
            print(f"{out} is complete")
            return
        collect(settings, out, n_workers=self.workers, resume=(out / MANIFEST_NAME).exists(), quiet=False)

    # ------------------------------------------------------------------ stage 2
    def _train(self, scene: str, model: str, boxes: str) -> None:
        from ocdrive_agents.training.train import SUMMARY_FILE, TrainConfig, train

        out = self.run_dir(scene, model, boxes)
        if (out / SUMMARY_FILE).exists():
            print(f"{out} is trained")
            return
        cfg = TrainConfig(model=model, boxes=boxes, epochs=self.s.epochs, seed=self.seed)
        resume = (out / "resume").exists()
        summary = train(cfg, self.data(scene), out, resume=resume, overwrite=not resume, progress=False,
                        device=self.device)
        v = summary["history"][-1].get("val", {})
        print(f"{out}: val loss {v.get('loss', float('nan')):.4f}, accuracy {v.get('accuracy', float('nan')):.3f}, "
              f"{summary['frames_per_s']:.0f} frames/s")

    # ------------------------------------------------------------------ stage 3
    def _locations(self) -> list[tuple[str, str]]:
        from ocdrive_agents.evaluation.rollout import resolve_locations

        return resolve_locations("test", "all")

    def _evaluate(self, agent: str, boxes: str) -> None:
        from ocdrive_agents.evaluation.protocol import Protocol
        from ocdrive_agents.evaluation.rollout import format_table, run_evaluation

        protocol = Protocol(rollouts=self.s.rollouts, minutes=self.s.minutes)
        ck = None if agent in REFERENCE else {sc: self.run_dir(sc, agent, boxes) for sc in SCENES}
        doc = run_evaluation(agent, self._locations(), boxes, protocol, self.eval_dir(agent, boxes), checkpoint=ck,
                             seed=self.seed, workers=self.workers, video=agent in self.s.video, progress=False,
                             pool=self._rollout_pool())
        print(format_table(doc))

    def _rollout_pool(self):
        """One pool of rollout workers for every evaluation (saves starting torch in each)."""
        if self.workers < 2:
            return None
        if getattr(self, "_pool", None) is None:
            import multiprocessing as mp

            self._pool = mp.get_context("spawn").Pool(self.workers)
        return self._pool

    def close(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.terminate()
            pool.join()
            self._pool = None

    # ------------------------------------------------------------------ stage 4
    def _offline(self) -> None:
        from ocdrive_agents import offline

        offline.run(MODELS, self.data("urban"), self.work / "offline", fractions=self.s.fractions,
                    test_data=self.data("urban-test"), epochs=self.s.offline_epochs, seed=self.seed, progress=True,
                    device=self.device)

    def _dagger(self, model: str) -> None:
        from ocdrive_agents.dagger.rounds import DaggerConfig, run_dagger

        cfg = DaggerConfig(model=model, env_id=ENV_IDS["urban"], rounds=self.s.dagger_rounds,
                           frames_per_round=self.s.dagger_frames, seed=self.seed, boxes="gt",
                           epochs=self.s.epochs, round_epochs=self.s.dagger_round_epochs,
                           episode_s=self.s.episode_s, eval_rollouts=self.s.dagger_eval_rollouts,
                           eval_minutes=self.s.dagger_eval_minutes, workers=self.workers)
        out = self.work / "dagger" / model
        run_dagger(cfg, out, data=self.data("urban"), round0_checkpoint=self.run_dir("urban", model, "gt"),
                   resume=(out / "dagger.json").exists(), progress=False, device=self.device)

    # ------------------------------------------------------------------ stage 5
    def _report(self) -> None:
        from experiments import paper_report

        paper_report.write(self)
        if self.ship:
            ship_checkpoints(self)


def ship_checkpoints(study: Study) -> Path:
    """Copy every trained model's weights and config (no optimiser state, no logs) into the package."""
    from ocdrive_agents.policies.models import CONFIG_FILE, WEIGHTS_FILE
    from ocdrive_agents.evaluation.rollout import SHIPPED

    SHIPPED.mkdir(parents=True, exist_ok=True)
    for scene in SCENES:
        for model in MODELS:
            for boxes in BOXES:
                src = study.run_dir(scene, model, boxes)
                dst = SHIPPED / f"{scene}-{model}-{boxes}"
                dst.mkdir(parents=True, exist_ok=True)
                for name in (WEIGHTS_FILE, CONFIG_FILE):
                    shutil.copy2(src / name, dst / name)
    (SHIPPED / "README.md").write_text(
        f"# Shipped checkpoints\n\nTrained by `python -m experiments.paper --scale {study.s.name} --ship` "
        f"({study.s.describe()}).\n\n`<scene>-<model>-<boxes>/` holds one model: `model.safetensors` and its "
        "config, loadable with `ocdrive_agents.models.load_checkpoint(dir)`. `python -m ocdrive_agents.rollout "
        "--model NAME` uses them when there is no `runs/<scene>-<model>` of your own.\n")
    return SHIPPED


# ================================================================================ the CLI
def _git_commit() -> str | None:
    """The short commit of the code, with ``+changes`` when the working tree differs from it."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+changes" if dirty else "")) or None


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.paper", description=__doc__.split("\n\n")[0].replace("``", ""),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Scales:\n" + "\n".join(f"  {k}: {v.describe()}" for k, v in SCALES.items())
                                 + "\n\nExit codes: 0 done, 1 error (one line), 2 bad arguments, 130 interrupted.")
    ap.add_argument("--scale", required=True, choices=tuple(SCALES), help="how big a study (see below)")
    ap.add_argument("--work", type=Path, default=None, help="data, runs and logs (default: runs/paper-<scale>)")
    ap.add_argument("--out", type=Path, default=None, help="results and figures (default: experiments/results/<scale>)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help=f"parallel processes for collection and rollouts (default: {os.cpu_count() or 1})")
    ap.add_argument("--device", default="cpu", help="torch device for training, e.g. cuda (default: cpu)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the whole study (default: 0)")
    ap.add_argument("--only", default=None,
                    help="comma-separated stages to run now (collect, train, evaluate, offline, dagger, report); "
                         "default: all that are not finished")
    ap.add_argument("--overwrite", action="store_true", help="delete --work and start again")
    ap.add_argument("--readme", action="store_true",
                    help="also write the results into README.md's Results section (between its markers)")
    ap.add_argument("--ship", action="store_true",
                    help="copy the trained models into ocdrive_agents/checkpoints (what rollout uses by default)")
    return ap


STAGES = ("collect", "train", "evaluate", "offline", "dagger", "report")


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    scale = SCALES[args.scale]
    work = args.work or Path("runs") / f"paper-{args.scale}"
    out = args.out or ROOT / "experiments" / "results" / args.scale
    only = None
    try:
        if args.workers < 1:
            raise StudyError(f"--workers {args.workers} must be at least 1")
        if args.only:
            only = {x.strip() for x in args.only.split(",") if x.strip()}
            bad = sorted(only - set(STAGES))
            if bad:
                raise StudyError(f"--only: unknown stage(s) {', '.join(bad)}; choose from {', '.join(STAGES)}")
        if args.device != "cpu":
            import torch

            try:
                torch.empty(1, device=args.device)
            except (RuntimeError, AssertionError) as exc:
                raise StudyError(f"--device {args.device} is not usable here ({str(exc).splitlines()[0]}); "
                                 "use --device cpu") from None
        if work.exists() and not work.is_dir():
            raise StudyError(f"--work {work} exists and is not a directory")
        if args.overwrite and work.exists():
            shutil.rmtree(work)
        study = Study(scale, work, out, args.workers, args.device, args.seed, ship=args.ship)
    except OCDriveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    print(f"study {args.scale}: {scale.describe()}\nwork in {work}, logs in {work / 'logs'}, results in {out}",
          file=sys.stderr)
    try:
        study.run(only)
    except KeyboardInterrupt:
        print(f"\ninterrupted; finished tasks are kept in {work}; run the same command again to continue",
              file=sys.stderr)
        return 130
    except OCDriveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.readme and (out / "results.md").exists():
        from experiments.paper_report import update_readme

        if update_readme(ROOT / "README.md", out):
            print(f"README.md's Results section now shows {out / 'results.md'}", file=sys.stderr)
        else:
            print("README.md has no results markers; left it alone", file=sys.stderr)
    print(f"done in {time.perf_counter() - t0:.0f} s; results in {out / 'results.md'}, figures in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
