"""Run report: ``report.json`` for scripts and a self-contained ``report.html`` for people.

The HTML page embeds every picture as a data URI (depth-map thumbnails, the DSM hillshade and
an SVG of the camera layout), so it can be mailed around and opened offline.
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import cv2
import numpy as np

from . import __version__
from .atomic import write_json, write_text
from .io.colmap_bin import read_array

THUMB_WIDTH = 240


def _png_data_uri(bgr: np.ndarray) -> str:
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def depth_thumbnail(depth: np.ndarray, width: int = THUMB_WIDTH) -> np.ndarray:
    """Colour-mapped (turbo) thumbnail of a depth map; invalid pixels (<= 0) are black."""
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [2, 98])
        norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        # Near is warm: aerial depth maps then read like height maps.
        out = cv2.applyColorMap(((1 - norm) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        out[~valid] = 0
    h = max(1, round(depth.shape[0] * width / depth.shape[1]))
    return cv2.resize(out, (width, h), interpolation=cv2.INTER_AREA)


def camera_layout_svg(centres: np.ndarray, registered: list[bool], extent=None, size: int = 360) -> str:
    """Top view of camera centres (x east, y north) as inline SVG; ``extent`` = DSM bounds."""
    pts = np.asarray(centres, dtype=float).reshape(-1, 3)[:, :2]
    boxes = [pts] if len(pts) else []
    if extent is not None:
        x0, y0, x1, y1 = extent
        boxes.append(np.array([[x0, y0], [x1, y1]]))
    if not boxes:
        return "<p>no cameras</p>"
    allp = np.concatenate(boxes)
    lo, hi = allp.min(0), allp.max(0)
    span = max(float((hi - lo).max()), 1e-6) * 1.1
    mid = (lo + hi) / 2

    def to_svg(p):
        return ((p[0] - mid[0]) / span + 0.5) * size, (0.5 - (p[1] - mid[1]) / span) * size

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" '
             f'style="background:#f4f4f4;border:1px solid #ccc">']
    if extent is not None:
        (ax, ay), (bx, by) = to_svg((extent[0], extent[3])), to_svg((extent[2], extent[1]))
        parts.append(f'<rect x="{ax:.1f}" y="{ay:.1f}" width="{bx - ax:.1f}" height="{by - ay:.1f}" '
                     'fill="none" stroke="#888" stroke-dasharray="4 3"/>')
    if len(pts) > 1:
        path = " ".join(f"{x:.1f},{y:.1f}" for x, y in (to_svg(p) for p in pts))
        parts.append(f'<polyline points="{path}" fill="none" stroke="#9ab" stroke-width="1"/>')
    for p, ok in zip(pts, registered):
        x, y = to_svg(p)
        parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="4" fill="{"#2a7" if ok else "#d33"}"/>')
    parts.append("</svg>")
    return "".join(parts)


def _table(rows: list[tuple[str, object]]) -> str:
    cells = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in rows)
    return f"<table>{cells}</table>"


def _fmt(v, unit=""):
    if isinstance(v, float):
        return f"{v:.3g}{unit}"
    return f"{v}{unit}" if v is not None else "n/a"


def _georef_html(g: dict) -> str:
    """Sources, their residuals and the GCP / checkpoint tables of georef.json."""
    rows = [("CRS", g.get("crs") or f"none ({g.get('frame', 'colmap')} frame)"),
            ("method", g.get("method", "none")), ("tilt sigma", _fmt(g.get("tilt_sigma_deg"), " deg")),
            ("vertical datum", g.get("vertical_datum", "n/a")), ("GPS altitudes", g.get("gps_v", "n/a"))]
    if g.get("reason"):
        rows.append(("why not georeferenced", g["reason"]))
    for name, src in (g.get("sources") or {}).items():
        rms = src.get("rms_m", src.get("rms_deg"))
        unit = " deg" if "rms_deg" in src else " m"
        rms_txt = ", ".join(_fmt(v, unit) for v in rms) if isinstance(rms, list) else _fmt(rms, unit)
        rows.append((f"source {name}", f"{src.get('n')} obs, sigma {_fmt(src.get('sigma'))}, RMS {rms_txt}"))
    parts = [_table(rows)]
    for key, rms_key, title in (("gcps", "gcp_rms_m", "GCPs (in the fit)"),
                                ("checkpoints", "checkpoint_rms_m", "Checkpoints (held out)")):
        if g.get(key):
            cells = [(r["name"], f"dx {r['dx']:+.3f}  dy {r['dy']:+.3f}  dz {r['dz']:+.3f} m, "
                                 f"{r['n_images']} images, {r['reprojection_px']:.1f} px") for r in g[key]]
            rms = g.get(rms_key)
            if rms:
                cells.append(("RMS", f"horizontal {rms['horizontal']:.3f} m, vertical {rms['vertical']:.3f} m"))
            parts.append(f"<h3>{title}</h3>{_table(cells)}")
    return "".join(parts)


def write_report(out_dir: Path, report: dict, depth_maps: list[Path] = (), hillshade: Path | None = None,
                 camera_centres=None, camera_registered=None, max_thumbs: int = 12) -> tuple[Path, Path]:
    """Write ``report.json`` and a self-contained ``report.html`` into ``out_dir``."""
    out_dir = Path(out_dir)
    report = {"version": __version__, **report}
    json_path, html_path = out_dir / "report.json", out_dir / "report.html"
    write_json(json_path, report)

    stages = report.get("stages", {})
    stage_rows = [(name, f"{s.get('seconds', 0):.1f} s" + (" (resumed)" if s.get("skipped") else ""))
                  for name, s in stages.items()]
    summary = report.get("summary", {})
    summary_rows = [(k, _fmt(v)) for k, v in summary.items()]

    thumbs = []
    for p in list(depth_maps)[:max_thumbs]:
        name = Path(p).name.split(".")[0]
        uri = _png_data_uri(depth_thumbnail(read_array(p)))
        thumbs.append(f'<figure><img src="{uri}" alt="depth {html.escape(name)}">'
                      f"<figcaption>{html.escape(Path(p).name.replace('.geometric.bin', ''))}</figcaption></figure>")
    hill = ""
    if hillshade is not None and Path(hillshade).exists():
        img = cv2.imread(str(hillshade), cv2.IMREAD_COLOR)
        if img is not None:
            scale = min(1.0, 900 / img.shape[1])
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            hill = f'<img class="wide" src="{_png_data_uri(img)}" alt="DSM hillshade">'
    layout = ""
    if camera_centres is not None and len(camera_centres):
        reg = camera_registered if camera_registered is not None else [True] * len(camera_centres)
        layout = camera_layout_svg(camera_centres, reg, (report.get("dsm") or {}).get("extent"))
    georef_html = _georef_html(report.get("georef") or {})
    warnings = report.get("warnings", [])
    warn_html = "".join(f"<li>{html.escape(w)}</li>" for w in warnings) or "<li>none</li>"

    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>sdlmvs report: {html.escape(str(report.get('input', '')))}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1000px; color: #222; }}
h1 {{ font-size: 1.4em; }} h2 {{ font-size: 1.1em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }}
table {{ border-collapse: collapse; }} th, td {{ text-align: left; padding: 2px 12px 2px 0; }}
th {{ font-weight: 600; color: #555; }}
figure {{ display: inline-block; margin: 4px; }} figcaption {{ font-size: .8em; color: #555; }}
img.wide {{ max-width: 100%; }} .cols {{ display: flex; gap: 2em; flex-wrap: wrap; }}
</style></head><body>
<h1>sdlmvs-colmap {html.escape(__version__)} &mdash; {html.escape(str(report.get('input', '')))}</h1>
<div class="cols"><div><h2>Summary</h2>{_table(summary_rows)}</div>
<div><h2>Stages</h2>{_table(stage_rows)}</div></div>
<h2>Georeferencing</h2>{georef_html}
<h2>DSM hillshade</h2>{hill or '<p>no DSM</p>'}
<h2>Camera layout</h2><p>green: registered, red: not registered; dashed: DSM extent</p>{layout}
<h2>Depth maps</h2>{''.join(thumbs) or '<p>none</p>'}
<h2>Warnings</h2><ul>{warn_html}</ul>
<h2>Raw report</h2><pre>{html.escape(json.dumps(report, indent=2))}</pre>
</body></html>
"""
    write_text(html_path, page)
    return json_path, html_path
