"""Camera frames as the paper's Figs. 4 and 8 show them, and contact sheets of an evaluation's frames.

:func:`draw_attention_frame` draws one frame: boxes coloured by their selector weight (blue low,
red high; :func:`weight_colors`), kept boxes thick and dropped ones dashed, a pixel attention map
as a heat map, and a footer with the chosen action, the speed and the colour key. The rollout uses
it for its videos; :func:`plot_frames` puts an evaluation's saved frames on one sheet.
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import cv2
import numpy as np

from ocdrive_env.spec import SCENES
from ocdrive_env.control import ACTION_NAMES, N_ACTIONS

from ocdrive_agents.drivers import PolicyDriver, top_boxes

from .load import Evaluation, ReportError, load_frame
from .style import new_figure, save

#: Blue (low) -> cyan -> green -> yellow -> red (high): bright stops that stay visible on asphalt.
_CMAP_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_CMAP_RGB = np.array([(40, 70, 255), (0, 200, 255), (60, 210, 60), (255, 210, 0), (255, 30, 30)], np.float64)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_EXPERT_AMBER = np.array([255, 176, 0], np.float32)


def model_view(agent, obs: dict, intervened: bool) -> tuple[np.ndarray | None, ...]:
    """``(weights, selected, attention)`` of the policy's last frame for drawing: the selector
    weights ``[K]``, the boxes it selected ``bool [K]`` (its kept top-k; for a dense head, the
    k boxes of largest weight) and a pixel attention map ``[h, w]``; ``None`` for what the
    driver has not (a reference driver, or a frame the expert drove)."""
    last = getattr(agent, "last", None) if isinstance(agent, PolicyDriver) else None
    if last is None or intervened:             # the expert's own `last` is its state, not a policy's output
        return None, None, None
    weights, kept, attention = (None if v is None else v[0].numpy() for v in (last.weights, last.kept, last.attention))
    if weights is not None and kept is None and isinstance(agent, PolicyDriver):
        kept = top_boxes(weights[None], obs["box_mask"][None], obs["boxes"][None], agent.model.config.k)[0]
    return weights, kept, attention


def weight_colors(values: np.ndarray) -> np.ndarray:
    """Colours of values in [0, 1] on the blue (0) -> red (1) map of the frames.

    Args:
        values: ``float[...]``, clipped to [0, 1].
    Returns:
        ``uint8[..., 3]`` RGB.
    """
    v = np.clip(np.nan_to_num(np.asarray(values, np.float64)), 0.0, 1.0)
    rgb = np.stack([np.interp(v, _CMAP_STOPS, _CMAP_RGB[:, c]) for c in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8)


_HEAT_LUT = weight_colors(np.linspace(0.0, 1.0, 256)).astype(np.float32)


def _text(img: np.ndarray, text: str, org: tuple[int, int], fs: float, color, thickness: int = 1,
          outline: bool = True) -> None:
    if outline:
        cv2.putText(img, text, org, _FONT, fs, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, fs, tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def _dashed_rect(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], color, thickness: int, dash: int) -> None:
    (x0, y0), (x1, y1) = p0, p1
    for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        length = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
        for s in range(0, length + 1, 2 * dash):
            e = min(s + dash, length)
            f0, f1 = s / max(length, 1), e / max(length, 1)
            q0 = (int(round(a[0] + (b[0] - a[0]) * f0)), int(round(a[1] + (b[1] - a[1]) * f0)))
            q1 = (int(round(a[0] + (b[0] - a[0]) * f1)), int(round(a[1] + (b[1] - a[1]) * f1)))
            cv2.line(img, q0, q1, color, thickness, cv2.LINE_8)


# ------------------------------------------------------------------------------ checking the inputs
def _per_box(name: str, value, k: int, dtype) -> np.ndarray | None:
    if value is None:
        return None
    a = np.asarray(value, dtype=dtype).reshape(-1) if np.ndim(value) else np.asarray([value], dtype)
    if a.shape[0] != k:
        raise ReportError(f"{name} has {a.shape[0]} entries but there are {k} boxes; expected {name}[K] "
                          f"with one entry per row of boxes[K, 4]")
    return a


def _check_image(image: np.ndarray, scale) -> tuple[np.ndarray, int]:
    """The frame as ``uint8[H, W, 3]`` and the scale as an int in 1 .. 16."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ReportError(f"image has shape {img.shape}; expected uint8[H, W, 3] RGB")
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or not 1 <= scale <= 16:
        raise ReportError(f"scale={scale!r} must be an integer in [1, 16]")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img, int(scale)


def _check_boxes(boxes: np.ndarray, box_mask: np.ndarray, weights: np.ndarray | None, kept: np.ndarray | None):
    """``(boxes float[K, 4], mask bool[K], weights float[K] | None, kept bool[K] | None)``."""
    b = np.asarray(boxes, np.float64)
    if b.size == 0:
        b = b.reshape(0, 4)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ReportError(f"boxes has shape {b.shape}; expected float[K, 4] xyxy pixels")
    k = b.shape[0]
    mask = _per_box("box_mask", box_mask, k, np.float64).astype(bool)
    w = _per_box("weights", weights, k, np.float64)
    kp = _per_box("kept", kept, k, np.float64)
    return b, mask, w, None if kp is None else kp.astype(bool)


def _check_action(action) -> int | None:
    """The action as an int in 0 .. 8, or None for none (None or -1)."""
    if action is None:
        return None
    if isinstance(action, (bool, np.bool_)) or not float(action).is_integer() or not -1 <= int(action) < N_ACTIONS:
        raise ReportError(f"action={action!r} is not one of 0 .. {N_ACTIONS - 1} (or -1 / None for none)")
    return None if int(action) < 0 else int(action)


# ------------------------------------------------------------------------------ drawing
def _blend_attention(img: np.ndarray, attention) -> np.ndarray:
    """The frame ``uint8[H, W, 3]`` under the heat map of ``attention`` ``float[h, w]`` (any h, w),
    blended at camera resolution."""
    H, W = img.shape[:2]
    a = np.nan_to_num(np.asarray(attention, np.float64))
    if a.ndim != 2 or a.size == 0:
        raise ReportError(f"attention has shape {a.shape}; expected float[h, w]")
    a = a - a.min()
    a = a / a.max() if a.max() > 0 else a
    a = np.clip(cv2.resize(a.astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
    heat = _HEAT_LUT[(a * 255).astype(np.uint8)]             # weight_colors through a 256-entry table
    alpha = 0.2 + 0.4 * a                                    # the heat colour's share grows with attention,
    keep = (0.4 + 0.6 * a) * (1.0 - alpha)                   # and so does the frame's brightness
    return (img * keep[..., None] + heat * alpha[..., None]).astype(np.uint8)   # shares sum to <= 1


def _box_colors(real: np.ndarray, w: np.ndarray | None, kp: np.ndarray | None):
    """``(colours uint8[R, 3], drawing order [R], labelled box indices)`` of the real boxes ``real``:
    colour by weight relative to the largest, the heaviest drawn last; the kept (else the five
    heaviest) boxes are labelled. Without weights all white, none labelled."""
    if w is None:
        return np.full((len(real), 3), 235, np.uint8), np.arange(len(real)), set()
    wr = np.clip(np.nan_to_num(w[real]), 0.0, None)
    rel = wr / wr.max() if wr.max() > 0 else np.zeros_like(wr)
    order = np.argsort(rel, kind="stable")               # the heaviest drawn last, on top
    labelled = set(real[kp[real]]) if kp is not None else set(real[np.argsort(-rel, kind="stable")[:5]])
    return weight_colors(rel), order, labelled


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int], margin: int = 0) -> bool:
    """Whether the half-open rectangles ``a`` and ``b`` (x0, y0, x1, y1) come closer than ``margin`` pixels."""
    return a[0] < b[2] + margin and b[0] < a[2] + margin and a[1] < b[3] + margin and b[1] < a[3] + margin


def _label_spots(box, w: int, h: int, gap: int):
    """Candidate label rectangles ``(x0, y0, x1, y1)`` of a ``w`` x ``h`` label for ``box`` (int
    xyxy, inclusive), best first: above it (left-, then right-aligned), below it, inside its top-left
    corner, then slid sideways along the rows above and below, then one and two rows further out."""
    x0, y0, x1, y1 = (int(v) for v in box)
    lefts = (x0, x1 + 1 - w)
    slide = [x0 + k * (w + gap) // 2 * sgn for k in (1, 2, 3, 4) for sgn in (-1, 1)]
    for r in range(3):
        above, below = y0 - gap - h - r * (h + gap), y1 + 1 + gap + r * (h + gap)
        for x in (lefts + tuple(slide)) if r else lefts:
            yield x, above, x + w, above + h
        for x in (lefts + tuple(slide)) if r else lefts:
            yield x, below, x + w, below + h
        if r == 0:
            yield x0 + 2 * gap, y0 + 2 * gap, x0 + 2 * gap + w, y0 + 2 * gap + h
            for x in slide:
                yield x, above, x + w, above + h
            for x in slide:
                yield x, below, x + w, below + h


def place_labels(boxes: np.ndarray, sizes, shape: tuple[int, int], gap: int = 2) -> list[tuple[int, int, int, int] | None]:
    """Where to write one label per box so that no two labels overlap (nor touch).

    Greedy, in the order given (put the most important box first): each label takes the first
    spot of :func:`_label_spots` that lies on the canvas, keeps ``gap`` pixels from every label
    placed before and covers no other box; failing that, the first that covers another box but
    no label; a label with no free spot at all is left out (None).

    Args:
        boxes: ``int[N, 4]`` xyxy boxes in canvas pixels (inclusive corners).
        sizes: ``[(w, h)] * N``: each label's rectangle in pixels, its outline included.
        shape: ``(H, W)`` of the canvas.
        gap: pixels between a label and its box, and between two labels.
    Returns:
        ``[(x0, y0, x1, y1) | None] * N``: each label's half-open rectangle.
    """
    H, W = shape
    rects = [(int(b[0]), int(b[1]), int(b[2]) + 1, int(b[3]) + 1) for b in np.asarray(boxes).reshape(-1, 4)]
    placed: list[tuple[int, int, int, int]] = []
    out: list[tuple[int, int, int, int] | None] = []
    for i, (w, h) in enumerate(sizes):
        free = [c for c in _label_spots(rects[i][:2] + (rects[i][2] - 1, rects[i][3] - 1), w, h, gap)
                if c[0] >= 0 and c[1] >= 0 and c[2] <= W and c[3] <= H
                and not any(_overlaps(c, p, gap) for p in placed)]
        clear = [c for c in free if not any(_overlaps(c, r) for j, r in enumerate(rects) if j != i)]
        best = (clear or free or [None])[0]
        out.append(best)
        if best is not None:
            placed.append(best)
    return out


def _leader(canvas: np.ndarray, box, rect, col, gap: int) -> None:
    """A thin line from a label's rectangle ``rect`` to its ``box`` when the label is not beside it."""
    x0, y0, x1, y1 = (int(v) for v in box)
    above = rect[3] <= y0
    ly = rect[3] - 1 if above else rect[1]
    by = y0 if above else y1
    lx = int(np.clip((x0 + x1) // 2, rect[0], rect[2] - 1))
    bx = int(np.clip((rect[0] + rect[2]) // 2, x0, x1))
    if rect[0] <= x1 and x0 < rect[2] and abs(ly - by) <= gap + 1:
        return                                                   # the label touches its box
    if rect[1] >= y0 and rect[3] <= y1 + 1 and rect[0] >= x0 and rect[2] <= x1 + 1:
        return                                                   # inside the box
    cv2.line(canvas, (lx, ly), (bx, by), col, 1, cv2.LINE_AA)


def weight_labels(b: np.ndarray, real: np.ndarray, w: np.ndarray, labelled: set, s: int,
                  shape: tuple[int, int]) -> list[tuple[int, str, tuple[int, int, int, int]]]:
    """The weight labels of a frame scaled ``s`` times: ``[(box index, text, rectangle)]``, placed by
    :func:`place_labels` heaviest first (a label with no room is left out). ``b``: ``float[K, 4]``
    boxes in camera pixels; ``real``: indices of the real boxes; ``w``: ``float[K]`` weights;
    ``labelled``: the indices to label; ``shape``: ``(H, W)`` of the scaled canvas."""
    fs = 0.16 * s * 0.85
    idx = sorted(labelled, key=lambda i: (-float(np.nan_to_num(w[i])), i))
    texts = [f"{w[i]:.2f}" for i in idx]
    sizes = []
    for t in texts:
        (tw, th), _ = cv2.getTextSize(t, _FONT, fs, 3)          # the outline's thickness
        sizes.append((tw + 2, th + 4))
    boxes = np.array([_canvas_box(b[i], s, shape) for i in idx], int).reshape(-1, 4)
    rects = place_labels(boxes, sizes, shape, gap=max(1, s // 2 + 1))
    return [(i, t, r) for i, t, r in zip(idx, texts, rects) if r is not None]


def _canvas_box(box, s: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """A camera-pixel box ``float[4]`` as inclusive xyxy pixels of the canvas ``shape`` scaled ``s`` times."""
    Hs, Ws = shape
    x0, y0, x1, y1 = (np.asarray(box, np.float64) * s).round().astype(int)
    x0, x1 = sorted((int(np.clip(x0, 0, Ws - 1)), int(np.clip(x1, 0, Ws - 1))))
    y0, y1 = sorted((int(np.clip(y0, 0, Hs - 1)), int(np.clip(y1, 0, Hs - 1))))
    return x0, y0, x1, y1


def _draw_boxes(canvas: np.ndarray, b: np.ndarray, real: np.ndarray, w: np.ndarray | None,
                kp: np.ndarray | None, s: int) -> None:
    """Outline the real boxes on the scaled-up ``canvas``: solid when kept (or without a top-k head),
    dashed when dropped, thin and white without weights; then write the weights of the labelled ones
    where no two labels overlap (:func:`weight_labels`), with a leader line when not beside the box."""
    shape = canvas.shape[:2]
    colors, order, labelled = _box_colors(real, w, kp)
    col_of = {}
    for j in order:
        i = real[j]
        x0, y0, x1, y1 = _canvas_box(b[i], s, shape)
        col = col_of[i] = tuple(int(c) for c in colors[j])
        if w is None:
            cv2.rectangle(canvas, (x0, y0), (x1, y1), col, max(1, s // 2), cv2.LINE_8)
        elif kp is not None and not kp[i]:
            _dashed_rect(canvas, (x0, y0), (x1, y1), col, max(1, s // 2), dash=max(2, 2 * s))
        else:
            cv2.rectangle(canvas, (x0, y0), (x1, y1), col, max(2, s), cv2.LINE_8)
    if w is None or s < 2:
        return
    labels = weight_labels(b, real, w, labelled, s, shape)
    for i, _, rect in labels:
        _leader(canvas, _canvas_box(b[i], s, shape), rect, col_of[i], max(1, s // 2 + 1))
    for i, text, rect in labels:
        _text(canvas, text, (rect[0] + 1, rect[3] - 2), 0.16 * s * 0.85, col_of[i])


def _expert_banner(canvas: np.ndarray, s: int) -> None:
    """An amber band with "EXPERT" across the top of ``canvas``: the expert is driving."""
    fs = 0.16 * s
    bh = max(8, 9 * s)
    band = canvas[:bh].astype(np.float32)
    canvas[:bh] = np.clip(0.2 * band + 0.8 * _EXPERT_AMBER, 0, 255).astype(np.uint8)
    (tw, th), _ = cv2.getTextSize("EXPERT", _FONT, fs * 1.2, 2)
    cv2.putText(canvas, "EXPERT", ((canvas.shape[1] - tw) // 2, (bh + th) // 2), _FONT, fs * 1.2,
                (20, 20, 20), 2, cv2.LINE_AA)


def draw_attention_frame(image: np.ndarray, boxes: np.ndarray, box_mask: np.ndarray,
                         weights: np.ndarray | None = None, kept: np.ndarray | None = None,
                         attention: np.ndarray | None = None, action: int | None = None, scale: int = 3,
                         intervened: bool = False, speed: float | None = None) -> np.ndarray:
    """One camera frame as the paper's Figs. 4 and 8 show it.

    The frame is scaled up ``scale`` times. Each real box is outlined in the colour of its
    selector weight relative to the frame's largest weight (blue low -> red high, see
    :func:`weight_colors`): boxes a top-k head kept are thick and labelled with their weight
    (placed so that no two labels overlap, see :func:`place_labels`), dropped ones thin and dashed;
    without weights the boxes are thin and white. A pixel
    attention map is laid over the frame as a heat map (same colours, brighter where
    attended). A footer shows the action (its name and a 3 x 3 grid: columns left, straight,
    right; rows fast, slow, stop), the speed and the colour key; ``intervened`` adds an
    "EXPERT" banner.

    Args:
        image: ``uint8[H, W, 3]`` RGB camera frame.
        boxes: ``float[K, 4]`` xyxy boxes in image pixels (K may be 0).
        box_mask: ``[K]``, nonzero for a real box (padding rows are ignored).
        weights: ``float[K]`` selector weights, or None.
        kept: ``bool[K]`` boxes the top-k head used, or None (dense models: all drawn solid).
        attention: ``float[h, w]`` pixel attention over the feature map (any h, w), or None.
        action: the chosen discrete action in ``0 .. 8``, or None / -1 for none.
        scale: integer magnification, 1 .. 16.
        intervened: the expert is driving: adds the "EXPERT" banner.
        speed: ego speed in m/s written in the footer, or None.
    Returns:
        ``uint8[H * scale + footer, W * scale, 3]`` RGB, footer = ``12 * scale + 4`` pixels
        (the same size for every frame of one camera, so frames can go into one video).
    Raises:
        ReportError: on arrays of the wrong shape or an unknown action.
    """
    img, s = _check_image(image, scale)
    H, W = img.shape[:2]
    b, mask, w, kp = _check_boxes(boxes, box_mask, weights, kept)
    action = _check_action(action)
    if attention is not None:                 # blended at camera resolution, then scaled up with the frame
        img = _blend_attention(img, attention)
    canvas = cv2.resize(img, (W * s, H * s), interpolation=cv2.INTER_LINEAR if s > 1 else cv2.INTER_NEAREST)
    real = np.flatnonzero(mask)
    if len(real):
        _draw_boxes(canvas, b, real, w, kp, s)
    if intervened:
        _expert_banner(canvas, s)
    key = "weight" if w is not None and len(real) else "attention" if attention is not None else None
    return np.concatenate([canvas, _footer(W * s, s, action, speed, key, intervened)], axis=0)


# ------------------------------------------------------------------------------ the footer
def _action_grid(f: np.ndarray, x: int, cell: int, action: int | None) -> None:
    """The 3 x 3 action grid at column ``x`` of the footer: columns lateral, rows longitudinal."""
    for lat in range(3):
        for lon in range(3):
            p0 = (x + lat * cell, 3 + lon * cell)
            p1 = (p0[0] + cell - 2, p0[1] + cell - 2)
            on = action is not None and action == 3 * lat + lon
            cv2.rectangle(f, p0, p1, (245, 245, 245) if on else (90, 90, 90), -1 if on else 1)


def _colour_key(f: np.ndarray, x: int, s: int, base_y: int, key: str) -> None:
    """"low [ramp] high <key>" at the right end of the footer, where it fits right of column ``x``."""
    fh, width = f.shape[:2]
    fs = 0.16 * s
    lo_w = cv2.getTextSize("low", _FONT, fs * 0.85, 1)[0][0]
    hi_w = cv2.getTextSize(f"high {key}", _FONT, fs * 0.85, 1)[0][0]
    bar_w = 16 * s
    x1 = width - 4
    x0 = x1 - (lo_w + bar_w + hi_w + 4 * s)
    if x0 <= x:                               # the key only where it fits
        return
    _text(f, "low", (x0, base_y), fs * 0.85, (200, 200, 200), outline=False)
    bx = x0 + lo_w + 2 * s
    ramp = weight_colors(np.linspace(0, 1, bar_w))
    f[fh // 2 - 2 * s:fh // 2 + 2 * s, bx:bx + bar_w] = ramp[None]
    _text(f, f"high {key}", (bx + bar_w + 2 * s, base_y), fs * 0.85, (200, 200, 200), outline=False)


def _footer(width: int, s: int, action: int | None, speed: float | None, key: str | None,
            intervened: bool) -> np.ndarray:
    """The footer ``uint8[12 * s + 4, width, 3]``: action grid, action name, speed and colour key."""
    fh = 12 * s + 4
    f = np.full((fh, width, 3), 28, np.uint8)
    fs = 0.16 * s
    cell = max(3, (fh - 6) // 3)
    x = 4
    _action_grid(f, x, cell, action)
    x += 3 * cell + 3 * s
    base_y = (fh + int(22 * fs)) // 2
    label = ACTION_NAMES[action] if action is not None else "expert command" if intervened else "no action"
    _text(f, label, (x, base_y), fs, (245, 245, 245), outline=False)
    (tw, _), _ = cv2.getTextSize(label, _FONT, fs, 1)
    x += tw + 5 * s
    if speed is not None and np.isfinite(speed):
        sp = f"{float(speed):.1f} m/s"
        _text(f, sp, (x, base_y), fs, (200, 200, 200), outline=False)
        x += cv2.getTextSize(sp, _FONT, fs, 1)[0][0] + 5 * s
    if key is not None:
        _colour_key(f, x, s, base_y, key)
    return f


# ------------------------------------------------------------------------------ contact sheets
_FRAME_NAME = re.compile(r"(" + "|".join(map(re.escape, SCENES)) + r")_(.+)_(\d+)")


def _frame_title(p: Path) -> str:
    m = _FRAME_NAME.fullmatch(p.stem)
    return f"{m.group(1)}/{m.group(2)} · frame {int(m.group(3))}" if m else p.stem


def plot_frames(ev: Evaluation, path: Path, max_frames: int = 12, columns: int = 3, dpi: int = 150) -> Path | None:
    """Figs. 4 and 8: up to ``max_frames`` saved frames of one evaluation through :func:`draw_attention_frame`.

    Returns None when the evaluation saved no frames.
    """
    files = ev.frames
    if not files:
        return None
    if len(files) > max_frames:
        files = [files[i] for i in np.linspace(0, len(files) - 1, max_frames).round().astype(int)]
    tiles = [draw_attention_frame(**load_frame(f)) for f in files]
    ncol = min(columns, len(tiles))
    nrow = int(np.ceil(len(tiles) / ncol))
    th, tw = tiles[0].shape[:2]
    fig = new_figure(4.8 * ncol, (4.8 * th / tw + 0.3) * nrow + (0.65 if ncol == 3 else 1.1))
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, f, tile in zip(axes, files, tiles):
        ax.imshow(tile, interpolation="antialiased")
        ax.set_title(_frame_title(f), fontsize=9)
        ax.set_axis_off()
    for ax in axes[len(tiles):]:
        ax.set_visible(False)
    width = int(4.8 * ncol * 13)            # characters of a 10 pt line across the figure
    caption = [f"{ev.name}: box colour = selector weight relative to the frame's largest (blue low, red high), "
               "thick = kept, dashed = dropped; heat map = pixel attention.",
               "Footer: the chosen action (grid columns left / straight / right, rows fast / slow / stop) and the speed."]
    fig.suptitle("\n".join(textwrap.fill(c, width) for c in caption), fontsize=10)
    return save(fig, path, dpi)
