"""``index.html``: an evaluation's incident report, one static page to open in a browser.

The page needs no server and no network: its style and script are inline, its pictures files
beside it (the report's own figures, and the incident strips copied under ``incidents/``). It
shows

* the metrics table (every scope, mean [95% interval], interventions by cause);
* the figures the report draws (Figs. 5 and 6, the frame sheets);
* for each location its map (Fig. 7) and its incidents, each with its cause (and what was hit),
  when and where in the rollout, its context class, the route command and the light
  (:func:`~ocdrive_agents.evaluation.incidents.classify`) and the strip of the frames of the
  seconds before it (:mod:`~ocdrive_agents.evaluation.incidents`), or "no frames recorded" for a
  rollout driven without them (by an older version, or with ``--no-report``);
* filters by cause, location, context (and evaluation, for several), in plain JavaScript.

Every incident of the rollout records is on the page, so its counts are ``metrics.json``'s.
"""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

from ocdrive_agents.files import atomic_write, atomic_write_text
from ocdrive_agents.names import INCIDENT_CAUSES

from .load import Evaluation, protocol_note
from .maps import _location_key
from .style import slug
from .tables import TABLE_COLUMNS, _cell, metrics_rows

PAGE = "index.html"
STRIP_DIR = "incidents"

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1500px;padding:0 16px 40px;
color:#1b1b1b;background:#fafafa}
h1{font-size:1.5em;margin:18px 0 4px}h2{font-size:1.2em;margin:26px 0 8px;border-bottom:1px solid #ccc}
h3{font-size:1.05em;margin:18px 0 6px}.note{color:#555;font-size:.9em}
table{border-collapse:collapse;font-size:.8em;background:#fff}th,td{border:1px solid #ddd;padding:3px 6px;text-align:right}
th{background:#f0f0f0}td.l,th.l{text-align:left}.scroll{overflow-x:auto}
figure{margin:8px 0;display:inline-block;vertical-align:top}figure img{max-width:min(100%,760px);height:auto;
border:1px solid #ddd;background:#fff}img.map{max-width:min(100%,640px);height:auto;border:1px solid #ddd}
.filters{position:sticky;top:0;background:#fafafa;padding:8px 0;border-bottom:1px solid #ccc;z-index:2}
.filters button{margin:0 4px 4px 0;padding:3px 9px;border:1px solid #999;background:#fff;border-radius:3px;cursor:pointer}
.filters button.on{background:#333;color:#fff;border-color:#333}.filters select{margin-right:10px}
.incident{background:#fff;border:1px solid #ddd;border-left:6px solid #999;margin:8px 0;padding:6px 8px}
.incident.collision{border-left-color:#d62728}.incident.stuck{border-left-color:#e6b800}
.incident.offroad{border-left-color:#ff7f0e}.incident img{max-width:100%;height:auto;display:block;margin-top:4px}
.incident .head{font-size:.9em}.cause{font-weight:600}.ctx{background:#eef;padding:0 5px;border-radius:3px}
.frames{font-size:.75em;color:#444;margin:3px 0 0}.none{color:#a00;font-size:.85em;margin:4px 0 0}
[hidden]{display:none!important}
"""

_JS = """
(function(){
  var state={cause:"all",location:"all",context:"all",evaluation:"all"};
  function match(el){
    return ["cause","location","context","evaluation"].every(function(k){
      return state[k]==="all"||el.getAttribute("data-"+k)===state[k];});
  }
  function apply(){
    var n=0;
    document.querySelectorAll(".incident").forEach(function(el){var ok=match(el);el.hidden=!ok;if(ok)n++;});
    document.querySelectorAll("section.location").forEach(function(sec){
      sec.hidden=!(state.location==="all"||sec.getAttribute("data-location")===state.location);});
    document.getElementById("shown").textContent=String(n);
    document.querySelectorAll("button[data-cause]").forEach(function(b){
      b.classList.toggle("on",b.getAttribute("data-cause")===state.cause);});
  }
  document.querySelectorAll("button[data-cause]").forEach(function(b){
    b.addEventListener("click",function(){state.cause=b.getAttribute("data-cause");apply();});});
  ["location","context","evaluation"].forEach(function(k){
    var s=document.getElementById("f-"+k);
    if(s)s.addEventListener("change",function(){state[k]=s.value;apply();});});
  apply();
})();
"""


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _metrics_table(evals: list[Evaluation]) -> str:
    rows = metrics_rows(evals)
    head = ["evaluation", "scope", "rollouts"] + [name for _, name in TABLE_COLUMNS] + \
        [f"interventions: {c}" for c in INCIDENT_CAUSES]
    out = ["<div class='scroll'><table id='metrics'><thead><tr>"
           + "".join(f"<th{' class=l' if i < 2 else ''}>{_e(h)}</th>" for i, h in enumerate(head)) + "</tr></thead><tbody>"]
    for r in rows:
        cells = [f"<td class=l>{_e(r['evaluation'])}</td>", f"<td class=l>{_e(r['scope'])}</td>",
                 f"<td>{r['n_rollouts']}</td>"] + [f"<td>{_e(_cell(r, k))}</td>" for k, _ in TABLE_COLUMNS]
        cells += [f"<td data-cause='{c}'>{r[f'interventions_{c}']}</td>" for c in INCIDENT_CAUSES]
        out.append(f"<tr data-scope='{_e(r['scope'])}'>" + "".join(cells) + "</tr>")
    out.append("</tbody></table></div>")
    return "\n".join(out)


def _copy(src: Path, dst: Path) -> None:
    """``src`` to ``dst`` atomically (skipped when ``dst`` already has the same bytes)."""
    if dst.exists() and dst.stat().st_size == src.stat().st_size and dst.read_bytes() == src.read_bytes():
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(dst, lambda tmp: shutil.copyfile(src, tmp))


def _frames_line(entry: dict) -> str:
    parts = []
    for f in entry.get("frames") or []:
        if f.get("intervened"):
            parts.append(f"{f.get('dt_s', 0):+.2f} s: expert driving")
            continue
        sel = f.get("selected") or []
        parts.append(f"{f.get('dt_s', 0):+.2f} s: {f.get('action')} (expert {f.get('expert')}"
                     + (f"; selected {', '.join(f'{w:.2f}' for w in sel[:4])}" if sel else "") + ")")
    return " · ".join(parts)


def _incident_card(e: Evaluation, ei: int, multi: bool, r: dict, i: int, inc: dict, entry: dict | None,
                   strip: str | None) -> str:
    cause = str(inc.get("cause", "?"))
    what = f"{cause} ({inc['kind']})" if inc.get("kind") else cause
    if cause == "stuck" and inc.get("limit"):
        what += f" ({inc['limit']}" + (f", held by {inc['held']}" if inc.get("held") else "") + ")"
    context = entry.get("context", "unknown") if entry else "unknown"
    facts = [f"rollout {r.get('rollout', 0)}", f"incident {i + 1}", f"at {float(inc.get('time_s', 0)):.1f} s",
             f"after {float(inc.get('distance_m', 0)):.0f} m"]
    if entry:
        facts += [f"command {entry.get('command')}", f"light {entry.get('light')}"]
        if entry.get("intersection_m") is not None:
            facts.append(f"stop line {entry['intersection_m']:.0f} m")
    head = (f"<div class='head'>{_e(e.name) + ' · ' if multi else ''}<span class='cause'>{_e(what)}</span> · "
            f"<span class='ctx'>{_e(context)}</span> · {_e(' · '.join(facts))}</div>")
    if strip is not None:
        body = (f"<img class='strip' src='{_e(strip)}' alt='{_e(what)} at {float(inc.get('time_s', 0)):.1f} s: "
                f"the frames before it'>" f"<p class='frames'>{_e(_frames_line(entry))}</p>")
    else:
        body = "<p class='none'>no frames recorded</p>"
    return (f"<article class='incident {_e(cause)}' data-cause='{_e(cause)}' data-location='{_e(r['location'])}' "
            f"data-context='{_e(context)}' data-evaluation='{ei}' data-rollout='{r.get('rollout', 0)}'>"
            f"{head}{body}</article>")


def _incidents(evals: list[Evaluation], out: Path) -> tuple[dict[str, list[str]], list[dict]]:
    """Each location's incident cards, and every incident as ``{cause, location, context}``;
    the strips are copied under ``out/incidents/<evaluation>/`` (stale ones there removed)."""
    from ocdrive_agents.evaluation.incidents import INCIDENT_DIR, read_incidents

    cards: dict[str, list[str]] = {}
    seen: list[dict] = []
    multi = len(evals) > 1
    used = set()
    for ei, e in enumerate(evals):
        name = slug(e.name) or f"evaluation{ei}"
        while name in used:
            name += "_"
        used.add(name)
        folder = out / STRIP_DIR / name
        kept: set[str] = set()
        for r in e.rollouts:
            entries = read_incidents(e.path, r)
            for i, inc in enumerate(r.get("incidents") or []):
                entry = entries[i] if entries is not None else None
                strip = None
                src = e.path / INCIDENT_DIR / str(entry.get("strip")) if entry and entry.get("strip") else None
                if src is not None and src.is_file():
                    _copy(src, folder / src.name)
                    kept.add(src.name)
                    strip = f"{STRIP_DIR}/{name}/{src.name}"
                cards.setdefault(r["location"], []).append(_incident_card(e, ei, multi, r, i, inc, entry, strip))
                seen.append({"cause": inc.get("cause"), "location": r["location"],
                             "context": entry.get("context", "unknown") if entry else "unknown"})
        if folder.is_dir():
            for old in folder.glob("*.jpg"):
                if old.name not in kept:
                    old.unlink()
    return cards, seen


def _select(key: str, label: str, values: list[tuple[str, str]]) -> str:
    opts = "".join(f"<option value='{_e(v)}'>{_e(t)}</option>" for v, t in [("all", "all")] + values)
    return f"<label>{_e(label)} <select id='f-{key}'>{opts}</select></label>"


def _filters(evals: list[Evaluation], seen: list[dict], locations: list[str]) -> str:
    n = {c: sum(1 for s in seen if s["cause"] == c) for c in INCIDENT_CAUSES}
    buttons = [f"<button data-cause='all'>all ({len(seen)})</button>"]
    buttons += [f"<button data-cause='{c}'>{c} ({n[c]})</button>" for c in INCIDENT_CAUSES]
    contexts = sorted({s["context"] for s in seen})
    parts = ["<div class='filters' id='filters'>cause: " + "".join(buttons), "<br>",
             _select("location", "location", [(loc, loc) for loc in locations]),
             _select("context", "context", [(c, c) for c in contexts])]
    if len(evals) > 1:
        parts.append(_select("evaluation", "evaluation", [(str(i), e.name) for i, e in enumerate(evals)]))
    parts.append(f"<span>showing <b id='shown'>{len(seen)}</b> of <b id='total'>{len(seen)}</b> incidents</span></div>")
    return "\n".join(parts)


def _figure(path: Path, out: Path, caption: str) -> str:
    rel = path.relative_to(out) if path.is_relative_to(out) else path.name
    return f"<figure><img src='{_e(rel)}' alt='{_e(caption)}'><figcaption class='note'>{_e(caption)}</figcaption></figure>"


_CAPTIONS = {"fig5": "Driving performance (Fig. 5): distance between interventions, interventions and collisions "
                     "per 100 m, with 95% bootstrap intervals.",
             "fig6": "Interventions by cause and the distance driven between interventions (Fig. 6).",
             "fig4": "Saved camera frames (Figs. 4 and 8): boxes coloured by selector weight."}


def _location_section(loc: str, evals: list[Evaluation], out: Path, cards: list[str]) -> str:
    counts = {c: sum(int(r["interventions"].get(c, 0)) for e in evals for r in e.rollouts
                     if r["location"] == loc and isinstance(r.get("interventions"), dict)) for c in INCIDENT_CAUSES}
    summary = ", ".join(f"{counts[c]} {c}" for c in INCIDENT_CAUSES)
    map_png = out / f"fig7_map_{slug(loc)}.png"
    body = [f"<section class='location' data-location='{_e(loc)}'>",
            f"<h3>{_e(loc)}: {len(cards)} incident(s) ({_e(summary)})</h3>"]
    if map_png.is_file():
        body.append(f"<img class='map' src='{_e(map_png.name)}' alt='map of {_e(loc)} with every rollout and its "
                    "incidents'>")
    body += cards or ["<p class='note'>no incidents here</p>"]
    body.append("</section>")
    return "\n".join(body)


def write_html(evals: list[Evaluation], out: str | Path, figures: list[Path] = ()) -> Path:
    """Write ``out/index.html`` for ``evals`` (with the report's ``figures`` already in ``out``);
    returns its path. See the module docstring."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cards, seen = _incidents(evals, out)
    locations = sorted({r["location"] for e in evals for r in e.rollouts}, key=_location_key)
    title = "Incident report: " + ", ".join(e.name for e in evals)
    note = protocol_note(evals)
    km = sum(float(r.get("distance_m", 0.0)) for e in evals for r in e.rollouts) / 1000.0
    figs = [_figure(Path(f), out, _CAPTIONS.get(Path(f).name[:4], Path(f).stem)) for f in figures
            if not Path(f).name.startswith("fig7_map_")]
    counts = {"incidents": len(seen), **{c: sum(1 for s in seen if s["cause"] == c) for c in INCIDENT_CAUSES}}
    doc = ["<!DOCTYPE html>", "<html lang='en'><head><meta charset='utf-8'>",
           "<meta name='viewport' content='width=device-width, initial-scale=1'>",
           f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
           f"<h1>{_e(title)}</h1>",
           (f"<p class='note'>{len(locations)} location(s), {sum(len(e.rollouts) for e in evals)} rollout(s), "
            f"{km:.2f} km driven by the agent{'; ' + _e(note) if note else ''}. Each incident shows the frames of "
            "the seconds before it as the policy saw them (boxes coloured by selector weight, the selected ones "
            "thick and labelled; the action below; the expert's label above), then the frame of the incident.</p>"),
           "<h2>Metrics</h2><p class='note'>Mean over rollouts [95% bootstrap interval].</p>", _metrics_table(evals),
           "<h2>Figures</h2>", *figs,
           "<h2>Incidents by location</h2>", _filters(evals, seen, locations),
           *[_location_section(loc, evals, out, cards.get(loc, [])) for loc in locations],
           f"<script type='application/json' id='counts'>{json.dumps(counts)}</script>",
           f"<script>{_JS}</script></body></html>"]
    return atomic_write_text(out / PAGE, "\n".join(doc) + "\n")


__all__ = ["PAGE", "write_html"]
