"""Six models, BC against DAgger on the same starts: one markdown row per model, from the
``experiments.compare --json`` files beside this script (``python six_table.py urban|highway``)."""

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
LABELS = {"baseline": "baseline", "pixel_attention": "pixel attention", "dense": "dense", "heuristic": "heuristic",
          "sparse": "sparse", "sparse_concat": "sparse concat"}
HEAD = ["model", "BC: m between interventions", "DAgger: m between interventions",
        "DAgger minus BC, interventions /100 m (paired, 95%)", "DAgger collision / stuck / off-road",
        "DAgger: of the expert's m/min"]


def rows(scene: str) -> list[str]:
    out = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    for model, label in LABELS.items():
        path = HERE / f"{scene}-{model}.json"
        if not path.exists():
            out.append(f"| {label} | not run | | | | |")
            continue
        bc, dagger = list(json.loads(path.read_text())[scene].values())
        v, c = dagger["vs_reference"], dagger["by_cause"]
        out.append(f"| {label} | {bc['m_between']:.0f} | {dagger['m_between']:.0f} | "
                   f"{v['mean']:+.2f} [{v['ci_low']:+.2f}, {v['ci_high']:+.2f}] | "
                   f"{c['collision']} / {c['stuck']} / {c['offroad']} | {dagger['progress_vs_expert']:.0%} |")
    return out


if __name__ == "__main__":
    print("\n".join(rows(sys.argv[1])))
