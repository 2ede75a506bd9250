"""`harvest run`'s report: per-frame overlays and one self-contained HTML page.

The page has no external resources: inline CSS, every image embedded as a base64 `data:` URI (overlays JPEG,
workspace views PNG), no scripts, no links to fetch; it opens the same from a mail attachment as from the run
folder. Sections: the run's counts, the pipeline's time per stage, the plan summary, the fused octree's workspace
view (fused runs), then one row per frame (its overlay: each apple in its own colour with its fruit id, branches in
one colour; its fruit table: centre, radius, distance, status, pick order; its workspace from above and from the
side, drawn by `core.pipeline.views`, with the command that opens the run's Foxglove scene for a 3D view).
`report_frames` joins a run's frame records with the plan's picks into the rows the page shows.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.render.segmentation import ALPHA, BRANCH_RGB, instance_colours

REJECTED_RGB = (90, 90, 90)


# -- overlays ------------------------------------------------------------------------------------------------------

def draw_overlay(image: np.ndarray, *, masks: np.ndarray, semantic: np.ndarray | None, fruit_ids: Sequence[int],
                 statuses: Sequence[str], width: int = 640) -> np.ndarray:
    """The (H, W, 3) RGB image resized to `width`: branch pixels (semantic == 2) tinted in one colour, each fruit's
    mask in its own colour (`instance_colours`, in fruit order) with its outline and a tag with its id (grey tag:
    rejected by model-fruits)."""
    import cv2

    out = np.ascontiguousarray(image).copy()
    h, w = out.shape[:2]
    if semantic is not None:
        br = semantic == 2
        out[br] = (out[br] * (1 - ALPHA) + np.array(BRANCH_RGB) * ALPHA).astype(np.uint8)
    cols = instance_colours(len(masks))
    for m, c in zip(masks, cols):
        out[m] = (out[m] * (1 - ALPHA) + c * ALPHA).astype(np.uint8)
    k = width / float(w)
    size = (max(1, int(round(w * k))), max(1, int(round(h * k))))
    out = cv2.resize(out, size, interpolation=cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR)
    thick = max(1, int(round(width / 400)))
    scale = max(0.4, width / 1100)
    tags = []
    for m, c, fid, status in zip(masks, cols, fruit_ids, statuses):
        col = tuple(int(v) for v in c)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        contours = [np.round((cc.astype(np.float64) + 0.5) * k - 0.5).astype(np.int32) for cc in contours]
        cv2.drawContours(out, contours, -1, col, thick, cv2.LINE_AA)
        ys, xs = np.nonzero(m)
        if len(xs):
            tags.append((float(xs.mean() + 0.5) * k, float(ys.mean() + 0.5) * k, str(fid), col, status == "ok"))
    for cx, cy, text, col, ok in tags:  # tags last, so no mask covers one
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x0 = int(np.clip(cx - tw / 2 - 2, 0, max(size[0] - tw - 4, 0)))
        y0 = int(np.clip(cy - th / 2 - 2, 0, max(size[1] - th - base - 4, 0)))
        bg = col if ok else REJECTED_RGB
        fg = (0, 0, 0) if ok and sum(col) > 380 else (255, 255, 255)
        cv2.rectangle(out, (x0, y0), (x0 + tw + 4, y0 + th + base + 3), bg, cv2.FILLED)
        cv2.rectangle(out, (x0, y0), (x0 + tw + 4, y0 + th + base + 3), (0, 0, 0), 1)
        cv2.putText(out, text, (x0 + 2, y0 + th + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, fg, 1, cv2.LINE_AA)
    return out


def write_overlay_jpeg(path: str | Path, image_rgb: np.ndarray, *, quality: int = 85) -> None:
    from harvestcli.core.render.overlays import write_overlay

    write_overlay(path, image_rgb, quality=quality)


# -- the page ------------------------------------------------------------------------------------------------------

CSS = """
*{box-sizing:border-box}
body{font:14px/1.4 -apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,sans-serif;color:#1d2327;margin:0;
background:#f3f4f6}
main{max-width:1240px;margin:0 auto;padding:20px 24px 40px}
h1{font-size:22px;margin:0 0 4px}
h2{font-size:17px;margin:26px 0 10px;border-bottom:2px solid #d9dde3;padding-bottom:4px}
h3{font-size:15px;margin:0 0 6px;word-break:break-all}
.meta{color:#5b6470;font-size:13px}
.meta code{font-size:12px}
.cards{display:flex;flex-wrap:wrap;gap:10px;margin-top:14px}
.card{background:#fff;border:1px solid #dde1e6;border-radius:6px;padding:8px 14px;min-width:120px}
.card b{display:block;font-size:21px}
.card span{color:#5b6470;font-size:12px}
table{border-collapse:collapse;background:#fff;font-size:13px}
th,td{padding:3px 8px;border-bottom:1px solid #e6e8eb;text-align:left;white-space:nowrap}
th{background:#eef0f3;font-weight:600}
td.n,th.n{text-align:right;font-variant-numeric:tabular-nums}
.bar{display:inline-block;height:10px;background:#4f7cac;border-radius:2px;vertical-align:middle}
.two{display:flex;flex-wrap:wrap;gap:28px;align-items:flex-start}
.two>div{flex:1 1 460px;max-width:600px}
.frame{background:#fff;border:1px solid #dde1e6;border-radius:6px;padding:12px;margin:12px 0;display:grid;
grid-template-columns:440px minmax(0,1fr);gap:16px;align-items:start}
@media (max-width:900px){.frame{grid-template-columns:1fr}}
.frame img{width:100%;border-radius:3px;display:block}
.frame .noimg{padding:40px 0;text-align:center;color:#7a828c;background:#f5f6f8;border-radius:3px}
.frame table{width:100%;font-size:12px}
.frame th,.frame td{padding:2px 6px}
td.txt{white-space:normal;min-width:70px}
table.plan{width:100%}
table.plan td{white-space:normal}
.frame .counts{color:#5b6470;font-size:12px;margin-bottom:6px}
.sw{display:inline-block;width:11px;height:11px;border-radius:2px;border:1px solid #0005;vertical-align:-1px;
margin-right:5px}
.ok{color:#1d7a35}.rej{color:#a0452a}.planned{color:#1d7a35;font-weight:600}.skipped{color:#9a6a00}
.legend{font-size:12px;color:#5b6470;margin:6px 0}
.small{font-size:12px;color:#5b6470}
.ws{grid-column:1/-1;background:#fff}
.ws img{width:100%;max-width:1160px;border:1px solid #e6e8eb;border-radius:3px;display:block}
.ws p{margin:6px 0 0}
"""


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _num(v: Any, nd: int = 3, scale: float = 1.0) -> str:
    if v is None:
        return "–"
    return f"{float(v) * scale:.{nd}f}"


def _swatch(rgb: Sequence[int]) -> str:
    return f'<span class="sw" style="background:rgb({int(rgb[0])},{int(rgb[1])},{int(rgb[2])})"></span>'


def _data_uri(path: Path) -> str | None:
    try:
        data = path.read_bytes()
    except OSError:
        return None
    mime = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def image_indices(n: int, limit: int) -> set[int]:
    """The indices of the `limit` of `n` frames whose pictures the report embeds: all, else evenly spread."""
    if n <= limit:
        return set(range(n))
    if limit <= 0:
        return set()
    return {int(round(v)) for v in np.linspace(0, n - 1, limit)}


def _cards(summary: dict[str, Any], plan: dict[str, Any]) -> str:
    c = summary["counts"]
    t = summary["timings"]
    items = [
        (c["frames"], "frames" + (f" ({c['resumed']} resumed)" if c.get("resumed") else "")),
        (c["apples"], "apples segmented"),
        (c["fruits_ok"], f"fruits modelled ({c['fruits_rejected']} rejected)"),
        (c["obstacles"], f"obstacle boxes ({c['occupied_voxels']} voxels)"),
        (c["picks_planned"], f"picks planned ({c['picks_skipped']} skipped)"),
        (f"{1000 * t['per_frame_s']:.0f} ms", "per frame, all stages"),
    ]
    return '<div class="cards">' + "".join(f"<div class=card><b>{_e(v)}</b><span>{_e(k)}</span></div>"
                                           for v, k in items) + "</div>"


def _timings_table(summary: dict[str, Any]) -> str:
    stages = summary["timings"]["stages"]
    total = sum(v["total_s"] for v in stages.values()) or 1e-12
    rows = []
    for name, v in stages.items():
        share = v["total_s"] / total
        rows.append(f"<tr><td>{_e(name)}</td><td class=n>{v['total_s']:.3f}</td><td class=n>{v['mean_ms']:.1f}</td>"
                    f"<td class=n>{v['max_ms']:.1f}</td><td class=n>{100 * share:.0f}%</td>"
                    f'<td><span class="bar" style="width:{max(1, round(160 * share))}px"></span></td></tr>')
    t = summary["timings"]
    extra = []
    if t.get("octree_fuse_s"):
        extra.append(f"fusing the octree: {t['octree_fuse_s']:.3f} s")
    extra.append(f"ordering the picks and writing plan.json: {t['plan_finish_s']:.3f} s")
    if t.get("views_s"):
        extra.append(f"drawing the workspace views and scene.mcap: {t['views_s']:.3f} s")
    seg = t.get("segment_breakdown_s") or {}
    if seg:
        extra.append("segment's own split: " + ", ".join(f"{k} {seg[k]:.3f} s" for k in ("read", "pre", "forward", "post")
                                                          if k in seg))
    if summary.get("wall_s") is not None:
        extra.append(f"whole command: {summary['wall_s']:.2f} s (model load and report included)")
    return ("<table><tr><th>stage</th><th class=n>total s</th><th class=n>ms / frame</th><th class=n>max ms</th>"
            "<th class=n>share</th><th></th></tr>" + "".join(rows) + "</table>"
            f'<p class="small">{_e("; ".join(extra))}. Stages: read = decoding the source frame; segment = '
            "DaSNet forward + decoding + writing predictions; fruits = sphere Hough per apple; octree = points, "
            "voxels, obstacle boxes and their files; plan = poses, collision and IK checks; report = the overlay.</p>")


def _plan_table(plan: dict[str, Any]) -> str:
    s = plan["summary"]
    unit = "rad" if s.get("arm") == "ur5" else "m"
    rows = [("fruits considered", s["fruits"]), ("planned", s["planned"]), ("skipped", s["skipped"])]
    for reason, n in s.get("by_reason", {}).items():
        rows.append((f"  skipped: {reason}", n))
    rows += [("approach from the ±60° cone", s.get("approach_from_cone", 0)),
             ("own approach blocked", s.get("own_approach_blocked", 0)),
             ("obstacle boxes", s.get("obstacles", 0)),
             ("obstacles' frame", s.get("obstacles_frame", "")),
             (f"path length ({unit})", _num(s.get(f"path_length_{unit}"), 2)),
             ("gripper-tip path (m)", _num(s.get("path_length_m") if unit == "rad" else s.get("tip_path_length_m"), 2)),
             ("order cost: nearest neighbour → 2-opt", f"{_num(s.get('order_cost_nearest_neighbour'), 2)} → "
                                                       f"{_num(s.get('order_cost_2opt'), 2)}"),
             ("arm", f"{s.get('arm')}, home after each pick" if s.get("return_home") else s.get("arm"))]
    body = "".join(f"<tr><td>{_e(k)}</td><td class=n>{_e(v)}</td></tr>" for k, v in rows)
    return f'<table class="plan">{body}</table>'


def frame_title(fr: dict[str, Any], *, number: int, start_ns: int | None) -> str:
    """'frame 3 · t = 1.250 s · /cam/color@1700000001250000000': the frame's place in the run, its time from
    `start_ns` (the recording's start) and its key; no time for frames without a stamp (image folders)."""
    stamp = fr.get("stamp_ns") or 0
    if not stamp or start_ns is None:
        return f"frame {number} · {fr['key']}"
    return f"frame {number} · t = {(int(stamp) - int(start_ns)) / 1e9:.3f} s · {fr['key']}"


def _fruit_table(fr: dict[str, Any]) -> str:
    if not fr["fruits"]:
        return '<p class="small">No apple above the score threshold in this frame.</p>'
    cols = instance_colours(len(fr["fruits"]))
    rows = []
    for f, c in zip(fr["fruits"], cols):
        ok = f["status"] == "ok"
        centre = f.get("center_m") or [None, None, None]
        st = f'<span class="{"ok" if ok else "rej"}">{_e(f["status"])}</span>'
        if f.get("reason"):
            st += f' <span class="small">{_e(f["reason"])}</span>'
        ps = f.get("plan_status")
        plan = "–" if ps is None else f'<span class="{_e(ps)}">{_e(ps)}</span>'
        if ps == "skipped" and f.get("plan_reason") and f["plan_reason"] != "rejected":
            by = f.get("blocked_by") or []
            why = f["plan_reason"] + (f" by box {', '.join(str(b) for b in by)}" if by else "")
            plan += f' <span class="small">{_e(why)}</span>'
        elif ps == "planned" and f.get("approach_source") == "cone":
            plan += ' <span class="small">cone approach</span>'
        rows.append(
            f"<tr><td>{_swatch(c)}{_e(f['id'])}</td><td class=n>{_num(f.get('score'), 2)}</td>"
            + "".join(f"<td class=n>{_num(v, 3)}</td>" for v in centre)
            + f"<td class=n>{_num(f.get('radius_m'), 1, 1000)}</td><td class=n>{_num(f.get('distance_m'), 2)}</td>"
            f"<td class=txt>{st}</td><td class=txt>{plan}</td><td class=n>{_e(f['order']) if f.get('order') else '–'}</td></tr>")
    head = ("<tr><th>fruit</th><th class=n>score</th><th class=n>x m</th><th class=n>y m</th><th class=n>z m</th>"
            "<th class=n>radius mm</th><th class=n>distance m</th><th>model</th><th>plan</th><th class=n>pick</th></tr>")
    return f"<table>{head}{''.join(rows)}</table>"


def _mcap_line(mcap: str | None) -> str:
    if not mcap:
        return ""
    return (f'<p class="small">Interactive 3D view (the plan: fruits, approaches, obstacle boxes and observation poses '
            f"in the base frame): open <code>{_e(mcap)}</code> in Foxglove (File → Open local file), or run "
            f"<code>foxglove-studio {_e(shlex.quote(mcap))}</code>. It is what <code>harvest plan --mcap-out</code> "
            "writes.</p>")


def _workspace_block(rel: str | None, *, out_dir: Path, what: str, mcap: str | None) -> str:
    """A workspace view (embedded PNG) with the line that opens the run's MCAP beside it; '' without a view."""
    uri = _data_uri(out_dir / rel) if rel else None
    if uri is None:
        return ""
    return (f'<div class="ws"><img alt="workspace of {_e(what)}: top and side view" src="{uri}">'
            f'<p class="small">Workspace of {_e(what)} (<code>{_e(rel)}</code> in the run folder).</p>'
            f"{_mcap_line(mcap)}</div>")


def _frame_row(fr: dict[str, Any], *, out_dir: Path, with_image: bool, mcap: str | None = None) -> str:
    uri = _data_uri(out_dir / fr["overlay"]) if with_image else None
    img = (f'<img alt="overlay of {_e(fr["key"])}" src="{uri}">' if uri else
           '<div class="noimg">overlay not embedded (see the overlays folder)</div>')
    ok = sum(1 for f in fr["fruits"] if f["status"] == "ok")
    t = fr["timings_s"]
    ms = " · ".join(f"{k} {1000 * float(t.get(k, 0)):.0f}" for k in ("read", "segment", "fruits", "octree", "plan", "report"))
    oc = fr.get("octree") or {}
    octree = (f", {oc['obstacles']} obstacle boxes ({oc['occupied']} voxels)" if "obstacles" in oc else "")
    counts = (f"{fr['apples']} apples · {ok} modelled · {len(fr['fruits']) - ok} rejected · {fr['planned']} planned"
              f"{octree}")
    return (f'<div class="frame">{img}<div class="info"><h3>{_e(fr.get("title", fr["key"]))}</h3>'
            f'<div class="counts">{_e(counts)}<br>ms: {_e(ms)}</div>{_fruit_table(fr)}</div>'
            f'{_workspace_block(fr.get("workspace") if with_image else None, out_dir=out_dir, what=fr["key"], mcap=mcap)}'
            "</div>")


def render_report(*, summary: dict[str, Any], plan: dict[str, Any], frames: list[dict[str, Any]], out_dir: Path,
                  max_images: int = 200, views: dict[str, Any] | None = None) -> str:
    """The report page as one HTML string (see the module docstring). `views`: {"fused": the fused octree's
    workspace view (a PNG relative to `out_dir`), "mcap": the run's Foxglove scene file}; each frame's own view is
    its `workspace` entry."""
    views = views or {}
    mcap = views.get("mcap")
    out_dir = Path(out_dir)
    model = summary.get("model") or {}
    when = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    meta = (f"source <code>{_e(summary['source'])}</code> · weights <code>{_e(Path(summary['weights']).name)}</code> "
            f"({_e(model.get('model', ''))}, {_e(model.get('backbone', ''))}, {_e(model.get('device', ''))}) · "
            f"octree {_e(summary['octree_mode'].replace('_', ' '))} · {_e(when)}")
    with_img = image_indices(len(frames), max_images)
    # frame times count from the recording's start (summary's source_start_ns), else from the earliest frame
    start_ns = summary.get("source_start_ns") or min((int(f["stamp_ns"]) for f in frames if f.get("stamp_ns")),
                                                      default=None)
    frames = [{**fr, "title": frame_title(fr, number=i + 1, start_ns=start_ns)} for i, fr in enumerate(frames)]
    note = "" if len(with_img) == len(frames) else (
        f'<p class="small">Overlays embedded for {len(with_img)} of {len(frames)} frames (evenly spread); all are in '
        f"the overlays folder.</p>")
    legend = (f'<p class="legend">{_swatch(BRANCH_RGB)}branch · each apple has its own colour, its tag shows the '
              f'fruit id · {_swatch(REJECTED_RGB)}grey tag: rejected by model-fruits (see its reason) · centres in the '
              "camera frame (x right, y down, z forward) · pick = position in the plan's order · under each frame: its "
              "workspace from above and from the side in its camera frame (obstacle boxes by class, voxels, fruits by "
              "plan status, approaches from pre-grasp to grasp, blocked ones and their boxes in red, the camera's "
              "frustum)</p>")
    rows = "".join(_frame_row(fr, out_dir=out_dir, with_image=i in with_img, mcap=mcap) for i, fr in enumerate(frames))
    fused = _workspace_block(views.get("fused"), out_dir=out_dir, what="the fused octree", mcap=mcap)
    if fused:
        fused = (f'<h2>Workspace: the fused octree</h2><p class="legend">Every frame\'s fruits, approaches and '
                 f"camera frustum with the fused obstacles, in the base frame.</p>{fused}")
    files = summary.get("files") or {}
    files_line = " · ".join(f"<code>{_e(v)}</code>" for v in files.values())
    return (
        "<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8>"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>harvest run · {_e(Path(summary['source']).name)}</title><style>{CSS}</style></head><body><main>"
        f"<h1>harvest run report</h1><div class=meta>{meta}</div>{_cards(summary, plan)}"
        f'<div class="two"><div><h2>Time per stage</h2>{_timings_table(summary)}</div>'
        f"<div><h2>Plan</h2>{_plan_table(plan)}</div></div>"
        f"{fused}<h2>Frames</h2>{legend}{note}{rows}"
        f'<h2>Files</h2><p class="small">In the run folder: {files_line}</p>'
        "</main></body></html>\n")


def report_frames(records: list[dict[str, Any]], doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Per frame: what the report shows (fruit rows joined with their pick), from the run's frame records and
    plan.json's document."""
    picks = {(p["key"], p["fruit_id"]): p for p in doc["picks"]}
    out = []
    for r in records:
        rows = []
        scores = r.get("scores") or []
        for i, f in enumerate(r["fruits"]["fruits"]):
            p = picks.get((r["key"], f["id"]), {})
            c = f.get("center_m")
            rows.append({"id": f["id"], "score": scores[i] if i < len(scores) else None, "center_m": c,
                         "radius_m": f.get("radius_m"), "distance_m": float(np.linalg.norm(c)) if c else None,
                         "status": f["status"], "reason": f.get("reason") or "",
                         "plan_status": p.get("status"), "plan_reason": p.get("reason") or "",
                         "order": p.get("order"), "approach_source": p.get("approach_source"),
                         "blocked_by": p.get("blocked_by") or p.get("own_blocked_by") or []})
        planned = sum(1 for x in rows if x["plan_status"] == "planned")
        out.append({"key": r["key"], "stamp_ns": r["stamp_ns"], "overlay": r["overlay"], "apples": r["apples"],
                    "workspace": r.get("workspace"),
                    "octree": r["octree"], "timings_s": r["timings_s"], "fruits": rows, "planned": planned})
    return out


__all__ = ["draw_overlay", "image_indices", "render_report", "report_frames", "write_overlay_jpeg"]
