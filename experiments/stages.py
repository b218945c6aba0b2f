"""The study as a list of resumable tasks, and the stages they run.

:class:`Study` lists every task of a scale (:meth:`Study.tasks`), runs those not finished yet with
one progress bar, keeps what finished in ``<work>/study.json`` and one log per stage in
``<work>/logs/<stage>.log``. The stages call the project's own commands as functions:
``ocdrive_agents.data.collect``, ``ocdrive_agents.training.train``, the closed-loop evaluation,
``ocdrive_agents.offline`` and ``ocdrive_agents.dagger``; the report stage is
:mod:`experiments.paper_report`. ``python -m experiments.paper`` is the command.

``study.json`` is written before the first task (it marks the folder as a study's, see
:func:`clear_work`) and after each one. The evaluations share one pool of rollout workers, which
end by themselves, quietly, when the study process dies (:func:`ocdrive_agents.workers.start_pool`).
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ocdrive_agents.files import atomic_write, atomic_write_text, replace_directory, write_json
from ocdrive_env.spec import FRAME_HZ, SCENE_ENV_IDS, SCENES
from ocdrive_agents.names import MODEL_NAMES, OBJECT_MODELS, run_name
from ocdrive_env.errors import OCDriveError

from .study import (DAGGER_MODELS, DROP_MODEL, REFERENCE, SECOND_STREAMS, STATE_FILE, TRAININGS, Scale, StudyError,
                    dagger_dir, data_dir, default_training, drop_agent, drop_run_dir, eval_dir, foreign_entries,
                    offline_dir, on_policy_curve, onpolicy_dir, onpolicy_staging, own_stream, run_dir, selection_dir,
                    streams)

ONPOLICY_FILE = "onpolicy.json"
"""In a run folder made by on-policy training: the DAgger run and round its weights come from."""
COPIED = ("model.safetensors", "config.json", "metrics.csv", "train.json")
"""The files of a DAgger round that make the study's run folder (weights, config, log, summary)."""


@dataclass
class Task:
    """One resumable step of the study; ``run()`` does it (its output goes to the stage log)."""

    key: str                  # unique, e.g. "train/urban-sparse-gt"
    stage: str                # collect | train | evaluate | offline | dagger | report
    cost: float               # estimated seconds on a 2-core CPU (weights the progress bar)
    run: object = field(repr=False, default=None)


class Study:
    """One study: a scale, a work folder (data, runs, evaluations, logs, ``study.json``) and a results folder."""

    def __init__(self, scale: Scale, work: Path, out: Path, workers: int, device: str, seed: int = 0,
                 ship: bool = False, recipe: str = "drive", training: str | None = None,
                 boxes: str = "noisy") -> None:
        self.s, self.work, self.out = scale, Path(work), Path(out)
        self.workers, self.device, self.seed, self.ship = workers, device, seed, ship
        self.recipe = recipe              # the training recipe of every model (ocdrive_agents.training.config.RECIPES)
        self.training = default_training(recipe) if training is None else training   # TRAININGS
        if self.training not in TRAININGS:
            raise StudyError(f"training={self.training!r} is not one of {', '.join(TRAININGS)}")
        self.streams = streams(boxes)     # ground truth and the study's second box stream (SECOND_STREAMS)
        self.progress = True              # the study's progress bar (off with --quiet)
        self.state_path = self.work / STATE_FILE
        self.state = self._load_state()

    # ------------------------------------------------------------------ state
    def _settings(self) -> dict:
        settings = {"scale": asdict(self.s), "seed": self.seed}
        if self.recipe != "paper":        # a study of the paper's recipe keeps the settings it always had
            settings["recipe"] = self.recipe
        if self.training != "bc":         # so does a study of behavioural cloning
            settings["training"] = self.training
        if self.streams[1] != "noisy":    # and one of the noisy stream
            settings["boxes"] = self.streams[1]
        return settings

    @property
    def on_policy(self) -> bool:
        """Whether every model is trained on-policy (``--training dagger`` at a scale with rounds)."""
        return self.training == "dagger" and self.s.on_policy_rounds > 0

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
        write_json(self.state_path, self.state, indent=1)

    def prepare(self) -> None:
        """Create the work folder and its logs and write ``study.json`` before any task runs: from
        then on the folder is recognisably this study's (what ``--overwrite`` asks for)."""
        (self.work / "logs").mkdir(parents=True, exist_ok=True)
        self._save_state()

    # ------------------------------------------------------------------ tasks
    def tasks(self) -> list[Task]:
        """Every task of the study, in the order they run, each with its estimated seconds."""
        s, t = self.s, []
        for scene in SCENES:
            n = s.frames[scene]
            t.append(Task(f"collect/{scene}", "collect", n / 230, lambda sc=scene, n=n: self._collect(sc, n, "train")))
        t.append(Task("collect/urban-test", "collect", s.test_frames / 230,
                      lambda: self._collect("urban", s.test_frames, "test")))
        if self.streams[1] == "detector":               # the learned detector's boxes added to every dataset
            for name, n in [(sc, s.frames[sc]) for sc in SCENES] + [("urban-test", s.test_frames)]:
                t.append(Task(f"label/{name}", "label", 2 + n / 600, lambda d=name: self._label(d)))
        for scene in SCENES:
            for boxes in self.streams:
                for model in MODEL_NAMES:
                    if own_stream(model, boxes) != boxes:       # a box-agnostic model: its GT run stands for it
                        continue
                    cost = self._train_cost(scene, on_policy_curve(scene, model, boxes))
                    t.append(Task(f"train/{run_name(scene, model, boxes)}", "train", cost,
                                  lambda sc=scene, m=model, b=boxes: self._train(sc, m, b)))
        for k in range(1, s.seeds):                     # the extra training seeds: town models on GT boxes
            for model in MODEL_NAMES:
                cost = self._train_cost("urban")
                t.append(Task(f"train/{run_dir(self.work, 'urban', model, 'gt', k).name}", "train", cost,
                              lambda m=model, k=k: self._train("urban", m, "gt", k)))
        per_loc = s.rollouts * s.minutes * 60 * FRAME_HZ / (150 * min(self.workers, 2))
        per_eval, town_eval = 8 * per_loc + 6, 6.6 * per_loc + 6      # every held-out location; the towns
        for agent in REFERENCE:
            t.append(Task(f"evaluate/{agent}-gt", "evaluate", per_eval, lambda a=agent: self._evaluate(a, "gt")))
        for boxes in self.streams:
            for model in MODEL_NAMES:
                if own_stream(model, boxes) != boxes:
                    continue
                t.append(Task(f"evaluate/{model}-{boxes}", "evaluate", per_eval * 1.1,
                              lambda m=model, b=boxes: self._evaluate(m, b)))
        for k in range(1, s.seeds):
            for model in MODEL_NAMES:
                t.append(Task(f"evaluate/{eval_dir(self.work, model, 'gt', k).name}", "evaluate", town_eval,
                              lambda m=model, k=k: self._evaluate(m, "gt", k)))
        for k in s.drop_top:
            t.append(Task(f"evaluate/{drop_agent(DROP_MODEL, k)}-gt", "evaluate", town_eval,
                          lambda k=k: self._evaluate_dropped(k)))
        n_sel = min(s.selection_frames or s.test_frames, s.test_frames)
        t.append(Task("selection/urban", "selection", 4 + len(OBJECT_MODELS) * (s.seeds + 1) * n_sel / 300,
                      self._selection))
        off = 6 * s.offline_seeds * (4 * len(s.fractions) + 0.9 * sum(s.fractions) * s.frames["urban"]
                                     * s.offline_epochs / 1400)
        t.append(Task("offline/urban", "offline", off, self._offline))
        if not self.on_policy:      # on-policy training makes the learning curve itself (on_policy_curve)
            for model in DAGGER_MODELS:
                t.append(Task(f"dagger/{model}", "dagger", self._dagger_cost(), lambda m=model: self._dagger(m)))
        t.append(Task("report", "report", 30, self._report))
        return t

    def _train_cost(self, scene: str, curve: bool = False) -> float:
        """Estimated seconds of one model's training in ``scene`` (with its on-policy rounds, and
        with ``curve`` their evaluations: :func:`~experiments.study.on_policy_curve`)."""
        s, bc = self.s, 4 + 0.9 * self.s.frames[scene] * self.s.epochs / 1400
        if not self.on_policy:
            return bc
        if curve:
            bc += self._dagger_eval_cost()
        r, n = s.on_policy_rounds, s.on_policy_frames(scene)
        aggregate = sum(s.frames[scene] + i * n for i in range(1, r + 1))
        # learner episodes at about 400 frames/s on 2 cores, then each round's epochs on the aggregate at
        # about 3,500 frames/s (a quiet 5-round town run of 8,000 frames a round: 305 s for the rounds)
        return bc + r * (n / 400 + 4) + aggregate * s.on_policy_round_epochs / 3500

    def _dagger_cost(self) -> float:
        s, r = self.s, self.s.dagger_rounds
        return r * (s.dagger_frames / 120 + 8 + (s.frames["urban"] + r * s.dagger_frames) * s.dagger_round_epochs
                    / 1400) + self._dagger_eval_cost(r)

    def _dagger_eval_cost(self, rounds: int | None = None) -> float:
        """Estimated seconds of evaluating every round of a DAgger learning curve on the held-out towns."""
        s = self.s
        r = s.on_policy_rounds if rounds is None else rounds
        return (r + 1) * 6 * s.dagger_eval_rollouts * s.dagger_eval_minutes * 60 * FRAME_HZ / 300

    def run(self, only: set[str] | None = None) -> dict:
        """Run the tasks not finished yet (of the stages in ``only``; the report always), keeping each
        finished one in ``study.json``; returns the state."""
        from tqdm import tqdm

        todo = [x for x in self.tasks() if not self.state["tasks"].get(x.key, {}).get("done") or x.stage == "report"]
        if only:
            todo = [x for x in todo if x.stage in only]
        self.prepare()
        total = sum(x.cost for x in todo)
        # one bar for the whole study, weighted by each task's estimated seconds
        bar = tqdm(total=max(round(total), 1), unit="s (est.)", desc=f"study {self.s.name}", dynamic_ncols=True,
                   file=sys.stderr, disable=not self.progress)
        try:
            for task in todo:
                bar.set_description(f"{self.s.name}: {task.key}")
                t0 = time.perf_counter()
                self._run_task(task)
                wall = time.perf_counter() - t0
                self.state["tasks"][task.key] = {"done": True, "stage": task.stage, "wall_s": round(wall, 2),
                                                 "estimate_s": round(task.cost, 1)}
                self._save_state()
                bar.update(round(task.cost))
        finally:
            bar.close()
            self.close()
        return self.state

    def _run_task(self, task: Task) -> None:
        """One task with its output in the stage log; a failure is one line (a bug's traceback goes to the log)."""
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

    # ------------------------------------------------------------------ stage 1
    def _collect(self, scene: str, frames: int, locations: str) -> None:
        from ocdrive_agents.data.collect import Settings, collect
        from ocdrive_agents.data.dataset import MANIFEST_NAME, read_manifest

        name = scene if locations == "train" else f"{scene}-test"
        out = data_dir(self.work, name)
        seed = self.seed if locations == "train" else self.seed + 1
        settings = Settings(env_id=SCENE_ENV_IDS[scene], frames=frames, seed=seed, episode_s=self.s.episode_s,
                            locations=locations)
        if (out / MANIFEST_NAME).exists() and read_manifest(out).get("complete"):
            print(f"{out} is complete")
            return
        collect(settings, out, n_workers=self.workers, resume=(out / MANIFEST_NAME).exists(), quiet=False)

    def _label(self, name: str) -> None:
        """Add the learned detector's boxes to dataset ``name`` (every shard, in place, atomically;
        a shard already stamped with the shipped weights is skipped, so a rerun finishes the job)."""
        from ocdrive_agents.perception.label import label

        done, skipped = label(str(data_dir(self.work, name)), None)
        print(f"{data_dir(self.work, name)}: {done} shard(s) labelled, {skipped} already were")

    # ------------------------------------------------------------------ stage 2
    def _train(self, scene: str, model: str, boxes: str, seed_index: int = 0) -> None:
        from ocdrive_agents.training.train import SUMMARY_FILE, TrainConfig, train

        out = run_dir(self.work, scene, model, boxes, seed_index)
        if (out / SUMMARY_FILE).exists():
            print(f"{out} is trained")
            return
        if self.on_policy:
            self._train_on_policy(scene, model, boxes, seed_index, out)
            return
        from ocdrive_agents.training.config import recipe

        cfg = TrainConfig(model=model, boxes=boxes, epochs=self.s.epochs, seed=self.seed + seed_index,
                          **recipe(self.recipe))
        resume = (out / "resume").exists()
        summary = train(cfg, data_dir(self.work, scene), out, resume=resume, overwrite=not resume, progress=False,
                        device=self.device)
        v = summary["history"][-1].get("val", {})
        print(f"{out}: val loss {v.get('loss', float('nan')):.4f}, accuracy {v.get('accuracy', float('nan')):.3f}, "
              f"{summary['frames_per_s']:.0f} frames/s")

    def _train_on_policy(self, scene: str, model: str, boxes: str, seed_index: int, out: Path) -> None:
        """BC on the scene's demonstrations, then the scale's DAgger rounds (the learner drives on
        training locations, the expert labels every frame and takes over where the protocol would),
        in :func:`~experiments.study.onpolicy_dir`; the last round's model becomes ``out``. Only
        the learning-curve runs (:func:`~experiments.study.on_policy_curve`) evaluate each round."""
        from ocdrive_agents.dagger.rounds import SUMMARY_NAME, DaggerConfig, run_dagger

        s, curve = self.s, on_policy_curve(scene, model, boxes, seed_index)
        kind, param = s.on_policy_beta
        cfg = DaggerConfig(model=model, env_id=SCENE_ENV_IDS[scene], rounds=s.on_policy_rounds,
                           frames_per_round=s.on_policy_frames(scene), beta=kind, beta_param=param,
                           seed=self.seed + seed_index, boxes=boxes, epochs=s.epochs,
                           round_epochs=s.on_policy_round_epochs, episode_s=s.episode_s,
                           eval_rollouts=s.dagger_eval_rollouts if curve else 0, eval_minutes=s.dagger_eval_minutes,
                           workers=self.workers, recipe=self.recipe)
        dag = onpolicy_dir(self.work, scene, model, boxes, seed_index)
        started = (dag / SUMMARY_NAME).exists()
        if dag.exists() and not started:            # left before its first record: the study's own, redone
            shutil.rmtree(dag)
        doc = run_dagger(cfg, dag, data=data_dir(self.work, scene), resume=started, progress=False,
                         device=self.device)
        last = dag / f"round-{cfg.rounds}"
        print(f"{dag}: " + "; ".join(f"round {r['round']}: {r.get('frames_collected', 0)} frames"
                                     for r in doc["rounds"]))
        staging, aside = onpolicy_staging(self.work, out.name)   # the run folder appears whole, or not at all
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        for name in COPIED:
            shutil.copy2(last / name, staging / name)
        write_json(staging / ONPOLICY_FILE, {"dagger_run": str(dag.relative_to(self.work)), "round": cfg.rounds,
                                             "settings": doc["settings"]}, indent=1)
        replace_directory(staging, out, aside)

    # ------------------------------------------------------------------ stage 3
    def _locations(self, scenes=SCENES) -> list[tuple[str, str]]:
        from ocdrive_agents.evaluation.rollout import resolve_locations

        return [loc for sc in scenes for loc in resolve_locations("test", SCENE_ENV_IDS[sc])]

    def _evaluate(self, agent: str, boxes: str, seed_index: int = 0) -> None:
        """One agent on the held-out locations (an extra training seed: the towns only). Every
        agent drives the same starts: the rollout seeds follow from the study's seed alone."""
        scenes = SCENES if seed_index == 0 else ("urban",)
        ck = None if agent in REFERENCE else {sc: run_dir(self.work, sc, agent, boxes, seed_index) for sc in scenes}
        self._drive(agent, boxes, scenes, ck, eval_dir(self.work, agent, boxes, seed_index),
                    video=agent in self.s.video and seed_index == 0)

    def _evaluate_dropped(self, k: int) -> None:
        """:data:`~experiments.study.DROP_MODEL` (town, GT boxes, first seed) driving without its ``k``
        highest-weight boxes."""
        from ocdrive_agents.policies.checkpoint import with_drop_top

        ck = with_drop_top(run_dir(self.work, "urban", DROP_MODEL, "gt"), k, drop_run_dir(self.work, k))
        self._drive(DROP_MODEL, "gt", ("urban",), {"urban": ck}, eval_dir(self.work, drop_agent(DROP_MODEL, k), "gt"))

    def _drive(self, agent: str, boxes: str, scenes, checkpoint, out: Path, video: bool = False) -> None:
        from ocdrive_agents.evaluation.protocol import Protocol
        from ocdrive_agents.evaluation.rollout import format_table, run_evaluation

        protocol = Protocol(rollouts=self.s.rollouts, minutes=self.s.minutes)
        doc = run_evaluation(agent, self._locations(scenes), boxes, protocol, out, checkpoint=checkpoint,
                             seed=self.seed, workers=self.workers, video=video, progress=False,
                             pool=self._rollout_pool())
        print(format_table(doc))

    def _selection(self) -> None:
        from experiments.relevance import run_selection

        runs = {(m, b, k): run_dir(self.work, "urban", m, b, k) for m in OBJECT_MODELS for b in self.streams
                for k in (range(self.s.seeds) if b == "gt" else (0,))}
        run_selection(runs, data_dir(self.work, "urban-test"), selection_dir(self.work),
                      frames=self.s.selection_frames or None, seed=self.seed)

    def _rollout_pool(self):
        """One pool of rollout workers for every evaluation (saves starting torch in each)."""
        from ocdrive_agents import backends

        if self.workers < 2 or backends.current().is_ray:       # Ray: the rollouts are Ray tasks
            return None
        if getattr(self, "_pool", None) is None:
            from ocdrive_agents.workers import start_pool

            self._pool = start_pool(self.workers)
        return self._pool

    def close(self) -> None:
        """Stop the rollout workers, if any were started."""
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.terminate()
            pool.join()
            self._pool = None

    # ------------------------------------------------------------------ stage 4
    def _offline(self) -> None:
        from ocdrive_agents.training import offline

        offline.run(MODEL_NAMES, data_dir(self.work, "urban"), offline_dir(self.work), fractions=self.s.fractions,
                    test_data=data_dir(self.work, "urban-test"), epochs=self.s.offline_epochs, seed=self.seed,
                    progress=True, device=self.device, seeds=self.s.offline_seeds)

    def _dagger(self, model: str) -> None:
        from ocdrive_agents.dagger.rounds import DaggerConfig, run_dagger

        cfg = DaggerConfig(model=model, env_id=SCENE_ENV_IDS["urban"], rounds=self.s.dagger_rounds,
                           frames_per_round=self.s.dagger_frames, seed=self.seed, boxes="gt",
                           epochs=self.s.epochs, round_epochs=self.s.dagger_round_epochs,
                           episode_s=self.s.episode_s, eval_rollouts=self.s.dagger_eval_rollouts,
                           eval_minutes=self.s.dagger_eval_minutes, workers=self.workers, recipe=self.recipe)
        out = dagger_dir(self.work, model)
        run_dagger(cfg, out, data=data_dir(self.work, "urban"),
                   round0_checkpoint=run_dir(self.work, "urban", model, "gt"), resume=(out / "dagger.json").exists(),
                   progress=False, device=self.device)

    # ------------------------------------------------------------------ stage 5
    def _report(self) -> None:
        from experiments import paper_report

        paper_report.write(self.s, self.work, self.out, self.state)
        if self.ship:
            ship_checkpoints(self.s, self.work, on_policy=self.on_policy, recipe=self.recipe, boxes=self.streams)


def clear_work(work: Path, out: Path | None = None) -> list[str]:
    """Empty ``work`` for ``--overwrite``, but only when it is recognisably a study's work folder:
    it holds a ``study.json`` in this tool's format and nothing the study does not write there
    (:func:`~experiments.study.foreign_entries`; a results folder ``out`` inside it counts as the
    study's). Otherwise raises :class:`StudyError` and deletes nothing. Returns the names removed
    (the folder itself is kept, empty)."""
    work = Path(work)
    if not work.exists():
        return []
    if not work.is_dir():
        raise StudyError(f"--work {work} exists and is not a directory")
    entries = sorted(p.name for p in work.iterdir())
    if not entries:
        return []
    _check_state_file(work / STATE_FILE)
    foreign = foreign_entries(work, out)
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise StudyError(f"--overwrite refused: {work} holds what the study does not write ({shown}); nothing was "
                         "deleted; move those away or choose another --work")
    for name in entries:
        p = work / name
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    return entries


def _check_state_file(path: Path) -> None:
    """Refuse (:class:`StudyError`) unless ``path`` is a readable ``study.json`` of this tool."""
    why = None
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        why = f"it has no {path.name}"
    except (OSError, ValueError) as exc:
        why = f"its {path.name} is unreadable ({type(exc).__name__})"
    else:
        ok = (isinstance(doc, dict) and isinstance(doc.get("tasks"), dict)
              and isinstance(doc.get("settings"), dict) and isinstance(doc["settings"].get("scale"), dict))
        why = None if ok else f"its {path.name} is not a study's"
    if why:
        raise StudyError(f"--overwrite refused: {path.parent} is not a study work folder ({why}); nothing was "
                         "deleted; choose another --work, or empty it yourself")


def ship_checkpoints(scale: Scale, work: Path, on_policy: bool = False, recipe: str = "drive",
                     boxes: tuple[str, ...] = streams()) -> Path:
    """Copy every trained model's weights and config (no optimiser state, no logs) of the study in
    ``work`` into the package, for each of the study's box streams ``boxes`` (``on_policy``: the
    models are the last rounds of their on-policy training; ``recipe``: their training recipe, both
    said in the package's README). Shipped models of a stream this study did not train (the
    ``noisy`` ones after a ``--boxes detector`` study) are left as they are, and the README says so."""
    from ocdrive_agents.drivers import SHIPPED, shipped_checkpoint
    from ocdrive_agents.policies import CONFIG_FILE, WEIGHTS_FILE

    SHIPPED.mkdir(parents=True, exist_ok=True)
    for scene in SCENES:
        for model in MODEL_NAMES:
            for stream in boxes:
                src = run_dir(work, scene, model, stream)
                dst = shipped_checkpoint(scene, model, stream)
                dst.mkdir(parents=True, exist_ok=True)
                for name in (WEIGHTS_FILE, CONFIG_FILE):
                    atomic_write(dst / name, lambda tmp, f=src / name: shutil.copy2(f, tmp))
    left = [s for s in SECOND_STREAMS if s not in boxes
            and any(shipped_checkpoint(sc, m, s).is_dir() for sc in SCENES for m in MODEL_NAMES)]
    atomic_write_text(
        SHIPPED / "README.md",
        f"# Shipped checkpoints\n\nTrained by `python -m experiments.paper --scale {scale.name} --recipe {recipe} "
        f"--training {'dagger' if on_policy else 'bc'}{'' if boxes[1] == 'noisy' else ' --boxes ' + boxes[1]} --ship` "
        f"({scale.describe(on_policy)}). "
        + ("Each model is the last DAgger round of its on-policy training. " if on_policy
           else "Each model is trained by behavioural cloning alone. ")
        + "".join(f"The `<scene>-<model>-{s}` models are not this study's: it did not train on the `{s}` boxes, "
                  "so they are left from an earlier `--ship` (their `config.json` says how they were trained). "
                  for s in left)
        + "\n\n`<scene>-<model>-<boxes>/` holds one model: `model.safetensors` and its "
        "config, loadable with `ocdrive_agents.policies.load_checkpoint(dir)`. `python -m ocdrive_agents.rollout "
        "--model NAME` uses them when there is no `runs/<scene>-<model>-<boxes>` of your own.\n")
    return SHIPPED
