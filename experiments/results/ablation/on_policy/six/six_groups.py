"""Object-centric against object-agnostic, BC and DAgger, on the same starts (one training seed
each): ``python six_groups.py urban|highway EVAL_DIR``, EVAL_DIR holding the rollout folders
named in ../README.md."""

import sys

from experiments.paired import paired_rate
from ocdrive_agents.evaluation.report import load_evaluation

OBJECT, AGNOSTIC = ("dense", "heuristic", "sparse", "sparse_concat"), ("baseline", "pixel_attention")


def evaluation(root: str, scene: str, model: str, kind: str):
    if model == "sparse":
        name = f"{scene}-shipped" if kind == "bc" else (f"{scene}-daggerA5" if scene == "urban" else f"{scene}-dagger5")
    else:
        name = f"{scene}-{model}-" + ("shipped" if kind == "bc" else "dagger5")
    return load_evaluation(f"{root}/{name}")


def main(scene: str, root: str) -> None:
    for kind in ("bc", "dagger"):
        def group(models):
            return {m: [evaluation(root, scene, m, kind)] for m in models}

        d = paired_rate(group(OBJECT), group(AGNOSTIC), scene=scene)
        s = paired_rate(group(["sparse"]), group(["baseline"]), scene=scene)
        print(f"{scene} {kind}: object-centric minus object-agnostic {d['mean']:+.2f} [{d['ci_low']:+.2f}, "
              f"{d['ci_high']:+.2f}] (rates {d['a']:.2f} vs {d['b']:.2f} /100 m, {d['starts']} starts); "
              f"sparse minus baseline {s['mean']:+.2f} [{s['ci_low']:+.2f}, {s['ci_high']:+.2f}]")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
