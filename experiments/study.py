"""The paper study's fixed facts, defined here once: its scales, the drivers it compares, the
paper's own numbers, where each output lives under the work folder, and its stages.

The model family, the labels, the scenes and the box streams are the project's (see
:mod:`ocdrive_agents.names`); this module adds only what belongs to the study.
"""

from __future__ import annotations

import contextlib
import subprocess
from dataclasses import dataclass
from pathlib import Path

from ocdrive_agents.files import TMP_SUFFIX
from ocdrive_env.spec import BOX_STREAMS, SCENES
from ocdrive_agents.names import MODEL_NAMES, OBJECT_AGNOSTIC, REFERENCE_DRIVERS, run_name
from ocdrive_env.errors import OCDriveError

ROOT = Path(__file__).resolve().parent.parent
"""The repository (README.md, ``experiments/results``)."""

REFERENCE: tuple[str, ...] = tuple(d for d in REFERENCE_DRIVERS if d.startswith("expert"))
"""The references the study evaluates beside the models: the expert and the expert through the PID."""
DAGGER_MODELS: tuple[str, ...] = ("sparse", "baseline")
"""The models of the DAgger comparison."""
DROP_MODEL = "sparse"
"""The model of the closed-loop counterfactual (driving without its top-k boxes, :attr:`Scale.drop_top`)."""

PAPER_TABLE_I: dict[str, tuple[float, ...]] = {
    "baseline": (2.52, 2.40, 2.29, 1.94, 1.80),
    "pixel_attention": (2.70, 2.33, 2.15, 1.96, 1.84),
    "dense": (2.34, 2.24, 2.07, 2.06, 2.01),
    "heuristic": (2.48, 2.39, 2.31, 2.13, 2.10),
    "sparse": (2.31, 2.23, 2.19, 2.07, 2.10),
    "sparse_concat": (2.37, 2.31, 2.04, 1.93, 1.82),
}
"""The paper's Table I (test cross-entropy on real dash-cam data), by model, per data fraction."""
PAPER_FRACTIONS: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5, 1.0)
"""The data fractions of :data:`PAPER_TABLE_I`'s columns."""

STAGES: tuple[str, ...] = ("collect", "label", "train", "evaluate", "selection", "offline", "dagger", "report")
"""The study's stages, in the order they run."""
TRAININGS: tuple[str, ...] = ("dagger", "bc")
"""How the study trains every model (``--training``): ``dagger``, behavioural cloning on the
demonstrations and then :attr:`Scale.on_policy_rounds` DAgger rounds on the model's own states with
the expert labelling every frame and taking over where the protocol would (the recipe that won
``experiments/results/ablation/on_policy``); ``bc``, behavioural cloning alone (the paper's)."""


def default_training(recipe: str) -> str:
    """``--training`` when it is not given: ``bc`` for the paper's recipe (the paper's preset is
    behavioural cloning), ``dagger`` for every other."""
    return "bc" if recipe == "paper" else "dagger"


SECOND_STREAMS: tuple[str, ...] = ("noisy", "detector")
"""The box stream the study trains and drives every object model on beside ground truth
(``--boxes``): ``noisy``, the statistical detector model recorded in every dataset, or
``detector``, the learned detector shipped in the package (its boxes are added to the collected
datasets by the study's ``label`` stage, :mod:`ocdrive_agents.perception.label`)."""


def streams(second: str = "noisy") -> tuple[str, str]:
    """The study's two box streams: ground truth and ``second`` (:data:`SECOND_STREAMS`)."""
    if second not in SECOND_STREAMS:
        raise StudyError(f"boxes={second!r} is not one of {', '.join(SECOND_STREAMS)}")
    return ("gt", second)


def settings_streams(settings: dict) -> tuple[str, str]:
    """The box streams of the study whose recorded settings (``study.json``) are ``settings``."""
    return streams(settings.get("boxes", "noisy"))


MAX_SEEDS = 10
"""The most training seeds a scale may ask for (names of the runs the work folder may hold)."""
MAX_DROP = 32
"""The largest k of :attr:`Scale.drop_top` (every box slot; ``ModelConfig.drop_top``'s own limit)."""


MIN_CLAIM_MINUTES = 5.0
"""The rollout of a scale that reports the paper's claims (minutes): the main job's
(:data:`ocdrive_agents.evaluation.protocol.STANDARD`, a test checks they agree), longer than both
stuck clocks."""


class StudyError(OCDriveError):
    """The study cannot start or go on; the message says what to do."""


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
    seeds: int = 1                   # training seeds of every town model on GT boxes (the claims' rows)
    offline_seeds: int = 1           # training seeds of each (model, fraction) of Table I
    drop_top: tuple = ()             # k of the closed-loop counterfactual: the sparse model driving without its top k
    selection_frames: int = 0        # held-out town frames of the relevance and counterfactual tables (0: all)
    on_policy_rounds: int = 0        # DAgger rounds after BC for every model (--training dagger; 0: BC only)
    on_policy_share: float = 0.2     # frames per on-policy round, as a share of the scene's demonstration frames
    on_policy_round_epochs: int = 2  # epochs on the aggregate per on-policy round
    on_policy_beta: tuple = ("exponential", 0.3)   # the expert's share of each round's frames (kind, parameter)

    def on_policy_frames(self, scene: str) -> int:
        """Frames per on-policy round in ``scene``."""
        return max(1, round(self.on_policy_share * self.frames[scene]))

    def describe(self, on_policy: bool = True) -> str:
        """The scale in one sentence. ``on_policy``: the study trains on-policy (``--training
        dagger``); then the DAgger learning curve is the town sparse and baseline models' own
        on-policy rounds, not the DAgger stage's rounds."""
        curve = on_policy and self.on_policy_rounds > 0
        dagger = (f"DAgger curve: the on-policy rounds of the town {' and '.join(DAGGER_MODELS)} models (GT boxes), "
                  f"each round evaluated {self.dagger_eval_rollouts} x {self.dagger_eval_minutes:g} min per held-out "
                  "town; " if curve else
                  f"DAgger: {self.dagger_rounds} round(s) of {self.dagger_frames:,} frames, {self.dagger_round_epochs} "
                  f"epoch(s) each, evaluated {self.dagger_eval_rollouts} x {self.dagger_eval_minutes:g} min per held-out "
                  "town; ")
        return (f"{self.frames['urban']:,} urban + {self.frames['highway']:,} highway demonstration frames "
                f"({self.episode_s:g} s episodes, noise injection), {self.epochs} epochs at batch 128; "
                f"{self.seeds} training seed(s) of the town models on GT boxes; "
                f"{self.rollouts} rollout(s) x {self.minutes:g} min on each of the 8 held-out locations "
                f"(the same starts for every model); "
                f"offline: fractions {', '.join(f'{f:g}' for f in self.fractions)} x {self.offline_epochs} epochs, "
                f"{self.offline_seeds} seed(s), tested on {self.test_frames:,} frames from the held-out towns; "
                + dagger
                + (f"on-policy (--training dagger): every model BC then {self.on_policy_rounds} DAgger round(s) of "
                   f"{self.on_policy_share:.0%} of its scene's frames, {self.on_policy_round_epochs} epoch(s) each"
                   if curve else "on-policy: none at this scale (every model is BC)" if not self.on_policy_rounds
                   else "on-policy: none (--training bc: every model is BC)"))


SCALES: dict[str, Scale] = {
    "tiny": Scale("tiny", frames={"urban": 480, "highway": 360}, episode_s=20.0, test_frames=240, epochs=1,
                  rollouts=1, minutes=0.1, fractions=(0.5, 1.0), offline_epochs=1, dagger_rounds=1,
                  dagger_frames=120, dagger_round_epochs=1, dagger_eval_minutes=0.1, seeds=2, offline_seeds=2,
                  drop_top=(1,), on_policy_rounds=0),
    "small": Scale("small", frames={"urban": 20000, "highway": 10000}, episode_s=60.0, test_frames=4000, epochs=3,
                   rollouts=1, minutes=MIN_CLAIM_MINUTES, fractions=PAPER_FRACTIONS, offline_epochs=2, dagger_rounds=2,
                   dagger_frames=3000, dagger_round_epochs=1, dagger_eval_minutes=MIN_CLAIM_MINUTES, seeds=3,
                   offline_seeds=2, drop_top=(1,), selection_frames=2000, on_policy_rounds=3),
    "medium": Scale("medium", frames={"urban": 40000, "highway": 20000}, episode_s=60.0, test_frames=8000, epochs=3,
                    rollouts=2, minutes=MIN_CLAIM_MINUTES, fractions=PAPER_FRACTIONS, offline_epochs=1, dagger_rounds=2,
                    dagger_frames=6000, dagger_round_epochs=1, dagger_eval_minutes=MIN_CLAIM_MINUTES, seeds=3,
                    offline_seeds=3, drop_top=(1, 3), selection_frames=4000, on_policy_rounds=5),
    "large": Scale("large", frames={"urban": 160_000, "highway": 80_000}, episode_s=120.0, test_frames=16_000,
                   epochs=3, rollouts=3, minutes=10.0, fractions=PAPER_FRACTIONS, offline_epochs=2, dagger_rounds=5,
                   dagger_frames=16_000, dagger_round_epochs=2, dagger_eval_minutes=MIN_CLAIM_MINUTES, seeds=3,
                   offline_seeds=3, drop_top=(1, 3), selection_frames=8000, on_policy_rounds=5),
    "paper": Scale("paper", frames={"urban": 800_000, "highway": 800_000}, episode_s=120.0, test_frames=50_000,
                   epochs=3, rollouts=10, minutes=10.0, fractions=PAPER_FRACTIONS, offline_epochs=3,
                   dagger_rounds=5, dagger_frames=50_000, dagger_round_epochs=1, dagger_eval_minutes=10.0,
                   dagger_eval_rollouts=3, seeds=3, offline_seeds=3, drop_top=(1, 3), on_policy_rounds=5),
}
"""``tiny``: a smoke run of a few minutes (its claims mean nothing; no on-policy rounds); ``small``:
about 2 hours on a 2-core CPU (1.5 with ``--training bc``); ``medium``: about 5 hours there (2.7);
``large``: about 18 hours there, for a GPU machine or a Ray cluster; ``paper``: the paper's
protocol, for a GPU machine. (Times: the progress bar's cost model, :meth:`Study.tasks`.)
Every scale that reports claims drives rollouts of at least :data:`MIN_CLAIM_MINUTES`, longer than
both stuck clocks of the protocol (15 s, and 60 s while something holds the car), so a car that
stands for ever is counted. ``medium``'s BC study (9 rollouts of 1 minute per location) was
measured at 7342 s; its on-policy rerun on 2 x 5 minutes (``--boxes detector``) at about 13,200 s
of quiet-machine task time (docs/study.md), and it detected a paired difference of 0.41
interventions per 100 m, 34 % of its mean rate (the report's power table,
:func:`experiments.paired.power_table`)."""


# ------------------------------------------------------------------------------ the work folder
STATE_FILE = "study.json"
"""The study's bookkeeping at the top of the work folder (its settings and finished tasks)."""


def data_dir(work: Path, name: str) -> Path:
    """A collected dataset: ``urban``, ``highway`` (training locations) or ``urban-test`` (held-out towns)."""
    return Path(work) / "data" / name


def seed_suffix(index: int) -> str:
    """The name suffix of training seed ``index`` (0: none, the study's own seed; k: ``-seed<k>``,
    trained with the study's seed + k)."""
    return f"-seed{index}" if index else ""


def own_stream(model: str, boxes: str) -> str:
    """The box stream whose run and evaluation stand for ``model`` on ``boxes``: ``gt`` for the
    models that see only pixels (:data:`~ocdrive_agents.names.OBJECT_AGNOSTIC`: their training and
    their driving do not depend on the boxes, so the study trains and drives them once), else
    ``boxes``."""
    return "gt" if model in OBJECT_AGNOSTIC else boxes


def run_dir(work: Path, scene: str, model: str, boxes: str, seed_index: int = 0) -> Path:
    """One trained model, ``runs/<scene>-<model>-<boxes>[-seed<k>]`` (:func:`~ocdrive_agents.names.run_name`;
    a box-agnostic model's GT run for either stream, :func:`own_stream`)."""
    return Path(work) / "runs" / (run_name(scene, model, own_stream(model, boxes)) + seed_suffix(seed_index))


def eval_dir(work: Path, agent: str, boxes: str, seed_index: int = 0) -> Path:
    """One closed-loop evaluation of a model or reference on the held-out locations,
    ``eval/<agent>-<boxes>[-seed<k>]`` (the extra seeds drive the towns only; a box-agnostic
    model's GT evaluation for either stream, :func:`own_stream`)."""
    return Path(work) / "eval" / (f"{agent}-{own_stream(agent, boxes)}" + seed_suffix(seed_index))


def drop_agent(model: str, k: int) -> str:
    """The agent name of ``model`` driving without its ``k`` highest-weight boxes (the closed-loop
    counterfactual; its evaluation is ``eval/<model>-drop<k>-gt``, towns only)."""
    return f"{model}-drop{k}"


def drop_run_dir(work: Path, k: int) -> Path:
    """The copy of :data:`DROP_MODEL`'s first town run on GT boxes executed without its top ``k``
    boxes, ``runs/urban-<model>-gt-drop<k>`` (the same weights)."""
    run = run_dir(work, "urban", DROP_MODEL, "gt")
    return run.with_name(f"{run.name}-drop{k}")


def selection_dir(work: Path) -> Path:
    """The relevance and counterfactual tables of the selector models (``selection.json``)."""
    return Path(work) / "selection"


def offline_dir(work: Path) -> Path:
    """The Table I study."""
    return Path(work) / "offline"


def dagger_dir(work: Path, model: str) -> Path:
    """One model's DAgger rounds."""
    return Path(work) / "dagger" / model


def on_policy_curve(scene: str, model: str, boxes: str, seed_index: int = 0) -> bool:
    """Whether the on-policy training of this run is also the study's DAgger learning curve (each
    round evaluated on the held-out towns): the first seed of the :data:`DAGGER_MODELS` in town
    on GT boxes."""
    return scene == "urban" and model in DAGGER_MODELS and boxes == "gt" and seed_index == 0


def onpolicy_dir(work: Path, scene: str, model: str, boxes: str, seed_index: int = 0) -> Path:
    """The DAgger run behind one model's on-policy training (``--training dagger``): round 0 is its
    BC run, the last round is the model the study evaluates (copied to :func:`run_dir`).
    ``onpolicy/<run name>``, or :func:`dagger_dir` where it is the learning curve
    (:func:`on_policy_curve`)."""
    if on_policy_curve(scene, model, own_stream(model, boxes), seed_index):
        return dagger_dir(work, model)
    return Path(work) / "onpolicy" / run_dir(work, scene, model, boxes, seed_index).name


def onpolicy_staging(work: Path, name: str) -> tuple[Path, Path]:
    """Where run ``name``'s folder is put together from its last DAgger round, and where the one it
    replaces waits (:func:`~ocdrive_agents.files.replace_directory`): beside the DAgger runs."""
    root = Path(work) / "onpolicy"
    return root / f"{name}.staging", root / f"{name}.replaced"


def _own_folders(work: Path) -> dict[str, set[str] | None]:
    """The folders the study writes at the top of ``work``: name -> the names it writes inside
    (``None``: the folder belongs to one tool whole)."""
    data = {data_dir(work, n).name for scene in SCENES for n in (scene, f"{scene}-test")}
    seeds = range(MAX_SEEDS)
    runs = {run_dir(work, sc, m, b, k).name for sc in SCENES for m in MODEL_NAMES for b in BOX_STREAMS for k in seeds}
    runs |= {drop_run_dir(work, k).name for k in range(1, MAX_DROP + 1)}
    evals = {eval_dir(work, a, "gt").name for a in REFERENCE}
    evals |= {eval_dir(work, m, b, k).name for m in MODEL_NAMES for b in BOX_STREAMS for k in seeds}
    evals |= {eval_dir(work, drop_agent(DROP_MODEL, k), "gt").name for k in range(1, MAX_DROP + 1)}
    onpolicy = runs | {p.name for n in runs for p in onpolicy_staging(work, n)}
    return {"logs": {f"{s}.log" for s in STAGES}, "data": data, "runs": runs, "eval": evals,
            offline_dir(work).name: None, selection_dir(work).name: None,
            "dagger": {dagger_dir(work, m).name for m in DAGGER_MODELS}, "onpolicy": onpolicy}


def foreign_entries(work: Path, out: Path | None = None) -> list[str]:
    """The paths in ``work`` (relative, sorted) that the study does not write: anything at its top
    but the files ``study.json`` (and its temporary file) and the folders ``logs``, ``data``,
    ``runs``, ``eval``, ``offline``, ``dagger`` and ``onpolicy``, and anything inside those but the
    study's own stage logs, datasets, runs, evaluations and DAgger runs. The inside of each dataset, run or
    evaluation is its tool's and is not looked at. A results folder ``out`` inside ``work`` is
    the study's too."""
    work = Path(work)
    files, folders = {STATE_FILE, STATE_FILE + TMP_SUFFIX}, _own_folders(work)
    if out is not None:
        with contextlib.suppress(ValueError):
            inside = Path(out).resolve().relative_to(work.resolve()).parts
            if inside:
                folders.setdefault(inside[0], None)
    foreign = []
    for top in sorted(work.iterdir()):
        real_dir = top.is_dir() and not top.is_symlink()
        if top.name in files and top.is_file() and not top.is_symlink():
            continue
        if top.name not in folders or not real_dir:
            foreign.append(top.name)
        elif folders[top.name] is not None:
            foreign += [f"{top.name}/{p.name}" for p in sorted(top.iterdir()) if p.name not in folders[top.name]]
    return foreign


def git_commit() -> str | None:
    """The short commit of the code, with ``+changes`` when the working tree differs from it."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+changes" if dirty else "")) or None
