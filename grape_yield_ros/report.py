"""Pictures of a ``process`` run: per-frame overlays and one self-contained HTML report.

* :func:`overlay` draws a frame's berries on its colour image: each berry's sphere as a circle
  of its model radius (colour: detection source; a dashed look for sizes that did not come from
  the image), its radius in mm where the frame is not crowded, and a header line with the
  count, mean radius and mass.
* :func:`write_report` builds ``OUT/report.html`` from what ``process`` wrote (``summary.json``,
  ``berries.csv``, ``overlays/``): the totals, a radius histogram, the count and mass per
  frame, a map of mass per capture where the frames carry a GPS fix, a 3D view of the spheres
  (drag to turn), and the overlays. Everything is inline (SVG, a small script, JPEG thumbnails
  as data URIs): it opens offline, from a USB stick, in any browser.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import os
from pathlib import Path

import cv2
import numpy as np

from .core.berries import Berries
from .core.registration import project

#: BGR per detection source
SOURCE_COLOURS = {"fused": (80, 220, 80), "yolo": (40, 150, 255), "peak": (220, 80, 220)}


def overlay(image_bgr: np.ndarray, berries: Berries, calib, title: str = "") -> np.ndarray:
    """The colour image (any size: scaled from the full-resolution calibration) with each berry drawn."""
    img = image_bgr.copy()
    h, w = img.shape[:2]
    s = np.array([w / calib.color.width, h / calib.color.height])
    thick = max(1, round(w / 800))
    n = len(berries)
    if n:
        Cc = berries.centres_m @ calib.R.T + calib.T
        uv, _ = project(Cc, calib.color)
        uv = (uv + 0.5) * s - 0.5
        f = 0.5 * (calib.color.fx * s[0] + calib.color.fy * s[1])
        r_px = f * berries.radius_m / np.maximum(Cc[:, 2], 1e-6)
        label = n <= 150 and np.median(r_px) >= 12
        for i in np.argsort(-Cc[:, 2]):                    # far first, near on top
            if not np.all(np.isfinite(uv[i])):
                continue
            c = tuple(int(round(x)) for x in uv[i])
            col = SOURCE_COLOURS.get(str(berries.source[i]), (255, 255, 255))
            measured = str(berries.size_source[i]) in ("colour", "hough")
            cv2.circle(img, c, max(1, int(round(r_px[i]))), col, thick if measured else max(1, thick // 2),
                       cv2.LINE_AA)
            if label:
                cv2.putText(img, f"{berries.radius_m[i] * 1e3:.1f}", (c[0] - int(r_px[i] * 0.5), c[1] + 4),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.35 * thick, col, max(1, thick // 2), cv2.LINE_AA)
    if title:
        bar = max(18, int(h * 0.035))
        cv2.rectangle(img, (0, 0), (w, bar), (0, 0, 0), -1)
        cv2.putText(img, title, (6, int(bar * 0.75)), cv2.FONT_HERSHEY_SIMPLEX, bar / 32.0, (255, 255, 255),
                    max(1, thick // 2), cv2.LINE_AA)
    return img


def write_image_atomic(path: Path, img: np.ndarray) -> None:
    """PNG/JPEG by suffix, written under a temporary name and renamed into place."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise OSError(f"could not encode {path.name}")
    tmp = path.with_name("." + path.name + ".partial")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------- report
def _read_berries(out: Path) -> dict[int, list[dict]]:
    per: dict[int, list[dict]] = {}
    path = out / "berries.csv"
    if path.is_file():
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                per.setdefault(int(row["frame"]), []).append(row)
    return per


def _svg_bars(values, labels, width=560, height=200, colour="#4a8", unit="", title="") -> str:
    vals = [float(v) for v in values]
    top = max(vals) if vals and max(vals) > 0 else 1.0
    n = max(len(vals), 1)
    bw = (width - 50) / n
    parts = [f'<svg viewBox="0 0 {width} {height + 40}" width="{width}" height="{height + 40}" role="img">',
             f'<title>{html.escape(title)}</title>',
             f'<line x1="40" y1="{height}" x2="{width - 5}" y2="{height}" stroke="#888"/>',
             f'<text x="2" y="12" font-size="11">{top:.4g}{html.escape(unit)}</text>',
             f'<text x="2" y="{height}" font-size="11">0</text>']
    step = max(1, n // 12)
    for i, (v, lab) in enumerate(zip(vals, labels)):
        x = 42 + i * bw
        bh = (height - 10) * v / top
        parts.append(f'<rect x="{x:.1f}" y="{height - bh:.1f}" width="{max(bw - 2, 1):.1f}" height="{bh:.1f}" '
                     f'fill="{colour}"><title>{html.escape(str(lab))}: {v:.4g}{html.escape(unit)}</title></rect>')
        if i % step == 0:
            parts.append(f'<text x="{x + bw / 2:.1f}" y="{height + 14}" font-size="10" text-anchor="middle">'
                         f'{html.escape(str(lab))}</text>')
    parts.append("</svg>")
    return "".join(parts)


def _svg_map(points, width=560, height=320) -> str:
    """Mass per capture at its GPS fix: an equirectangular local plot, circle area ~ mass."""
    lat = np.array([p[0] for p in points])
    lon = np.array([p[1] for p in points])
    mass = np.array([p[2] for p in points])
    k = np.cos(np.radians(lat.mean()))
    x_m = (lon - lon.mean()) * k * 111_320.0
    y_m = (lat - lat.mean()) * 110_540.0
    span = max(np.ptp(x_m), np.ptp(y_m), 1.0)
    sx = (width - 60) / span
    cx, cy = x_m.min() + np.ptp(x_m) / 2, y_m.min() + np.ptp(y_m) / 2
    big = max(mass.max(), 1e-9)
    parts = [f'<svg viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img">',
             f'<title>mass per capture at its GPS fix</title><rect width="{width}" height="{height}" fill="#f4f8f0"/>']
    for (la, lo, m, lab), x, y in zip(points, x_m, y_m):
        px = width / 2 + (x - cx) * sx
        py = height / 2 - (y - cy) * sx * (height - 60) / (width - 60)
        r = 4 + 16 * np.sqrt(m / big)
        parts.append(f'<circle cx="{px:.1f}" cy="{py:.1f}" r="{r:.1f}" fill="#7a3" fill-opacity="0.6" stroke="#350">'
                     f'<title>{html.escape(lab)}: {m:.1f} g at {la:.6f}, {lo:.6f}</title></circle>')
    bar = 10 ** np.floor(np.log10(span / 3)) if span > 3 else 1.0
    parts.append(f'<line x1="10" y1="{height - 12}" x2="{10 + bar * sx:.1f}" y2="{height - 12}" stroke="#000" '
                 f'stroke-width="2"/><text x="12" y="{height - 16}" font-size="11">{bar:g} m</text></svg>')
    return "".join(parts)


_VIEWER_JS = """
(function(){
const data = JSON.parse(document.getElementById('spheres-data').textContent);
const cv = document.getElementById('spheres'); const g = cv.getContext('2d');
const sel = document.getElementById('spheres-frame');
let yaw = 0.6, pitch = -0.3, dragging = null;
function draw(){
  const S = data[sel.value] || []; g.clearRect(0, 0, cv.width, cv.height);
  if (!S.length) return;
  let m = [0,0,0]; S.forEach(s => {m[0]+=s[0]; m[1]+=s[1]; m[2]+=s[2];}); m = m.map(v => v / S.length);
  let ext = 0.01; S.forEach(s => {ext = Math.max(ext, Math.hypot(s[0]-m[0], s[1]-m[1], s[2]-m[2]) + s[3]);});
  const k = 0.45 * Math.min(cv.width, cv.height) / ext, cy = Math.cos(yaw), sy = Math.sin(yaw),
        cp = Math.cos(pitch), sp = Math.sin(pitch);
  const P = S.map(s => { let x = s[0]-m[0], y = s[1]-m[1], z = s[2]-m[2];
    let x1 = cy*x + sy*z, z1 = -sy*x + cy*z; let y2 = cp*y - sp*z1, z2 = sp*y + cp*z1;
    return [cv.width/2 + k*x1, cv.height/2 + k*y2, z2, k*s[3], s[4]]; });
  P.sort((a, b) => b[2] - a[2]);
  P.forEach(p => { const gr = g.createRadialGradient(p[0]-p[3]/3, p[1]-p[3]/3, p[3]/8, p[0], p[1], p[3]);
    gr.addColorStop(0, '#eef6d0'); gr.addColorStop(1, p[4]); g.fillStyle = gr;
    g.beginPath(); g.arc(p[0], p[1], Math.max(p[3], 1), 0, 2*Math.PI); g.fill(); });
}
cv.addEventListener('mousedown', e => dragging = [e.clientX, e.clientY]);
window.addEventListener('mouseup', () => dragging = null);
window.addEventListener('mousemove', e => { if (!dragging) return;
  yaw += (e.clientX - dragging[0]) * 0.01; pitch += (e.clientY - dragging[1]) * 0.01;
  dragging = [e.clientX, e.clientY]; draw(); });
sel.addEventListener('change', draw); draw();
})();
"""

_CSS = """body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1100px;color:#222}
h1{font-size:1.5em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse}td,th{padding:2px 10px;border-bottom:1px solid #eee;text-align:right}
th:first-child,td:first-child{text-align:left}.grid{display:flex;flex-wrap:wrap;gap:8px}
.grid figure{margin:0}.grid img{width:340px;border:1px solid #ccc}.note{color:#666;font-size:.9em}"""


def write_report(out_dir, title: str = "Grape yield") -> Path:
    """``OUT/report.html`` from a ``process`` output directory (written atomically)."""
    out = Path(out_dir)
    summary = json.loads((out / "summary.json").read_text())
    per = _read_berries(out)
    frames = summary.get("frames", [])
    tot = summary.get("totals", {})
    radii = np.array([float(r["radius_mm"]) for rows in per.values() for r in rows if r["radius_mm"]])
    src = {}
    for rows in per.values():
        for r in rows:
            src[r["source"]] = src.get(r["source"], 0) + 1
    esc = html.escape
    body = [f"<h1>{esc(title)}</h1>",
            f'<p class="note">{esc(", ".join(summary.get("config", {}).get("bags", [])))} &middot; detector '
            f'{esc(str(summary.get("config", {}).get("detector")))} &middot; grape_yield_ros '
            f'{esc(str(summary.get("versions", {}).get("grape_yield_ros")))}</p>']
    if summary.get("error"):
        body.append(f'<p><b>Stopped early:</b> {esc(summary["error"])} (the frames before it are kept)</p>')
    rows = [("frames", tot.get("frames")), ("berries (each counted once)", tot.get("berry_count")),
            ("bunches (groups of views)", tot.get("bunches", "-")),
            ("berries summed over frames", tot.get("frames_sum", {}).get("berry_count", tot.get("berry_count"))),
            ("mean berry radius, mm", tot.get("mean_radius_mm")), ("volume, ml", tot.get("volume_ml")),
            ("mass, g", tot.get("mass_g"))]
    body.append("<h2>Totals</h2><table>" + "".join(f"<tr><td>{esc(k)}</td><td>{esc(str(v))}</td></tr>"
                                                  for k, v in rows) + "</table>")
    body.append(f'<p class="note">{esc(str(tot.get("counting", "")))}. {esc(str(tot.get("overlap_unresolved", "")))}'
                f' Detections by source: {esc(", ".join(f"{k} {v}" for k, v in sorted(src.items())))}.</p>')
    if len(radii):
        edges = np.arange(np.floor(radii.min()), np.ceil(radii.max()) + 0.5, 0.5)
        if len(edges) < 2:
            edges = np.array([radii.min() - 0.25, radii.min() + 0.25])
        counts, _ = np.histogram(radii, bins=edges)
        body.append("<h2>Berry radius</h2>" + _svg_bars(counts, [f"{e:.1f}" for e in edges[:-1]], unit=" berries",
                                                          title="berries per 0.5 mm of radius"))
        body.append(f'<p class="note">mm; median {np.median(radii):.2f}, 10-90 % {np.percentile(radii, 10):.2f}-'
                    f'{np.percentile(radii, 90):.2f} mm, {len(radii)} berry sightings</p>')
    if frames:
        labels = [str(f["frame"]) for f in frames]
        body.append("<h2>Berries per frame</h2>" + _svg_bars([f["berry_count"] for f in frames], labels,
                                                             title="berries per frame"))
        body.append("<h2>Mass per frame</h2>" + _svg_bars([f["mass_g"] for f in frames], labels, colour="#a74",
                                                          unit=" g", title="mass per frame, g"))
    gps = [(f["gps"]["latitude"], f["gps"]["longitude"], f["mass_g"], f"frame {f['frame']}") for f in frames
           if isinstance(f.get("gps"), dict) and all(np.isfinite([f["gps"].get("latitude", np.nan),
                                                                  f["gps"].get("longitude", np.nan)]))]
    if gps:
        body.append("<h2>Mass per capture on the map</h2>" + _svg_map(gps) +
                    f'<p class="note">{len(gps)} of {len(frames)} captures carry a GPS fix; circle area ~ mass</p>')
    else:
        body.append('<h2>Map</h2><p class="note">No capture carries a GPS fix: no map.</p>')
    # 3D spheres, per frame (colour by size source)
    sph = {}
    for k, rows_k in per.items():
        sph[str(k)] = [[round(float(r["x_m"]), 5), round(-float(r["y_m"]), 5), round(float(r["z_m"]), 5),
                        round(float(r["radius_mm"]) * 1e-3, 5),
                        "#6a8a2a" if r["source"] != "yolo" else "#4a6ab0"] for r in rows_k]
    if sph:
        opts = "".join(f'<option value="{k}">frame {k} ({len(v)} berries)</option>' for k, v in sorted(
            sph.items(), key=lambda kv: int(kv[0])))
        body.append('<h2>3D sphere model</h2><p class="note">drag to turn; spheres at each berry\'s model centre '
                    'and radius</p>' f'<select id="spheres-frame">{opts}</select><br>'
                    '<canvas id="spheres" width="640" height="420" style="border:1px solid #ccc"></canvas>'
                    f'<script type="application/json" id="spheres-data">{json.dumps(sph)}</script>'
                    f"<script>{_VIEWER_JS}</script>")
    ov = sorted((out / "overlays").glob("*.png")) if (out / "overlays").is_dir() else []
    if ov:
        figs = []
        for p in ov[:60]:
            img = cv2.imread(str(p))
            if img is None:
                continue
            scale = 680.0 / img.shape[1]
            if scale < 1:
                img = cv2.resize(img, (680, int(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                figs.append(f'<figure><img alt="{esc(p.name)}" src="data:image/jpeg;base64,'
                            f'{base64.b64encode(buf.tobytes()).decode()}"><figcaption class="note">{esc(p.stem)}'
                            "</figcaption></figure>")
        body.append("<h2>Frames</h2><p class=\"note\">circle: each berry's sphere (green fused, orange YOLO, "
                    "magenta depth peak; thin: size not measured in the image)</p><div class=\"grid\">"
                    + "".join(figs) + "</div>")
    page = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
            f"<style>{_CSS}</style></head><body>{''.join(body)}</body></html>\n")
    path = out / "report.html"
    tmp = out / ".report.html.partial"
    tmp.write_text(page)
    os.replace(tmp, path)
    return path
