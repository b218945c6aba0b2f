"""The flags of ``python -m ocdrive_agents.pretrain {collect,train}`` (see :mod:`ocdrive_agents.pretrain`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ocdrive_agents import cli, console
from ocdrive_agents.policies.pretrained import BACKBONE_FILE
from ocdrive_agents.pretrain.data import LabelSettings, collect_labelled
from ocdrive_agents.pretrain.train import PretrainConfig, export, held_out_line, pretrain
from ocdrive_env.spec import ENV_SCENES

PROG = "python -m ocdrive_agents.pretrain"


def build_parser() -> cli.Parser:
    ap = cli.Parser(prog=PROG, description="Pretrain the policies' backbone on the renderer's per-pixel classes (and depth).",
                    epilog="Exit codes: 0 done, 1 error (one line), 2 bad arguments, 130 interrupted "
                           "(collect: rerun the same command; train: add --resume).")
    sub = ap.add_subparsers(dest="what", required=True)
    d = LabelSettings()
    c = sub.add_parser("collect", help="labelled frames driven by the expert on the training locations")
    c.add_argument("--env", choices=tuple(ENV_SCENES), default=d.env_id, help=f"(default: {d.env_id})")
    c.add_argument("--frames", type=cli.positive_int, default=d.frames, help=f"frames kept (default: {d.frames})")
    c.add_argument("--seed", type=cli.seed, default=d.seed, help=f"seed of the episodes (default: {d.seed})")
    c.add_argument("--every", type=cli.positive_int, default=d.every,
                   help=f"steps between kept frames, at 12 Hz (default: {d.every})")
    c.add_argument("--episode-frames", type=cli.positive_int, default=d.episode_frames,
                   help=f"frames kept per episode (default: {d.episode_frames})")
    c.add_argument("--out", type=Path, required=True, help="folder of the collection (rerun to go on)")
    p = PretrainConfig()
    t = sub.add_parser("train", help="train the backbone with a segmentation head; --export ships it")
    t.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR", help="labelled collections")
    t.add_argument("--out", type=Path, required=True, help="run folder")
    t.add_argument("--epochs", type=cli.positive_int, default=p.epochs, help=f"(default: {p.epochs})")
    t.add_argument("--lr", type=cli.number(0.0, 1.0, "a learning rate", low_open=True), default=p.lr,
                   help=f"Adam learning rate (default: {p.lr:g})")
    t.add_argument("--batch-size", type=cli.positive_int, default=p.batch_size, help=f"(default: {p.batch_size})")
    t.add_argument("--val-fraction", type=cli.number(0.0, 0.99, "a fraction"), default=p.val_fraction,
                   help=f"episodes held out (default: {p.val_fraction:g})")
    t.add_argument("--seed", type=cli.seed, default=p.seed, help=f"(default: {p.seed})")
    t.add_argument("--depth-weight", type=cli.number(0.0, 100.0, "a weight"), default=p.depth_weight, metavar="W",
                   help="weight of a depth head's log-depth L1 loss beside the classes' (0: classes only; needs "
                        f"collections with depth) (default: {p.depth_weight:g})")
    t.add_argument("--threads", type=cli.nonneg_int, default=0, help="torch CPU threads (0: torch's choice)")
    t.add_argument("--resume", action="store_true", help="go on from the run's last finished epoch")
    t.add_argument("--export", action="store_true",
                   help=f"when done, write the backbone to the package ({BACKBONE_FILE.name}) or --export-to")
    t.add_argument("--export-to", type=Path, default=BACKBONE_FILE, metavar="FILE",
                   help="where --export writes the backbone's .safetensors (its .json goes beside it)")
    console.add_verbosity(ap, "warnings only")
    return ap


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    say = console.get_logger("pretrain").info
    if args.what == "collect":
        settings = LabelSettings(env_id=args.env, frames=args.frames, seed=args.seed, every=args.every,
                                 episode_frames=args.episode_frames)
        n = collect_labelled(settings, args.out, echo=say)
        print(f"{n} labelled frames in {args.out}")
        return cli.EXIT_OK
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    cfg = PretrainConfig(epochs=args.epochs, lr=args.lr, batch_size=args.batch_size, val_fraction=args.val_fraction,
                         seed=args.seed, depth_weight=args.depth_weight)
    doc = pretrain(cfg, args.data, args.out, resume=args.resume, echo=say)
    val = doc["history"][-1].get("val") if doc["history"] else None
    print(f"pretrained for {cfg.epochs} epochs -> {args.out}; {held_out_line(val)}")
    if args.export:
        command = f"{PROG} {shlex.join(a for a in argv if a != '--resume')}"
        to = export(args.out, command, args.export_to)
        print(f"backbone -> {to}")
    return cli.EXIT_OK


def _interrupted(args: argparse.Namespace) -> str:
    return ("interrupted; run the same command again to go on" if args.what == "collect"
            else f"interrupted; run the same command with --resume to go on from the last epoch in {args.out}")


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.pretrain``: exit code 0, 1 (an error), 2 (bad flags) or 130 (interrupted)."""
    given = list(sys.argv[1:] if argv is None else argv)
    return cli.run_main(build_parser(), argv, lambda args: _run(args, given), interrupted=_interrupted)


__all__ = ["build_parser", "main"]
