"""A self-contained, offline, interactive HTML view of the camera frusta.

No external scripts, fonts or network: one file with the camera geometry as inline JSON and a
small canvas viewer (drag to orbit, wheel to zoom, double-click to reset). Same geometry and
colours as the PLY; the world is shown with -Y up (image up for camera 0), like the PNG plot.
With thumbnails, the side panel shows each photo with its object box drawn in its camera's colour
(and the box's source: bboxes / masks / auto / whole); hovering a photo highlights its frustum.
"""

from __future__ import annotations

import base64
import html as html_lib
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from relpose_cli.export.ply import VERTS_PER_CAMERA, camera_colours, default_scale, frusta_mesh
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.io import write_text_atomic

_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>__TITLE__</title>
<style>
 body{margin:0;font:13px system-ui,sans-serif;background:#fafafa;color:#222}
 #wrap{display:flex;height:100vh}
 canvas{flex:1 1 0;min-width:0;height:100%;cursor:grab;background:#fff}
 #side{flex:none;width:300px;overflow:auto;padding:8px;border-left:1px solid #ddd}
 .card{margin:6px 0;padding:4px;border:1px solid #e4e4e4;border-radius:4px;background:#fff}
 .card:hover{border-color:#888} .ph{position:relative;line-height:0;margin-top:3px}
 .ph img{width:100%;display:block} .bx{position:absolute;border:2px solid;box-sizing:border-box}
 .cam{margin:2px 0;white-space:nowrap;overflow:hidden;text-overflow:ellipsis}
 .sw{display:inline-block;width:12px;height:12px;margin-right:6px;vertical-align:middle}
 small{color:#666}
</style></head><body>
<div id="wrap"><canvas id="c"></canvas><div id="side"><b>__TITLE__</b><br>
<small>drag: orbit &middot; wheel: zoom &middot; double-click: reset</small><div id="legend"></div>
</div></div>
<script id="data" type="application/json">__DATA__</script>
<script>
(function(){
 const D = JSON.parse(document.getElementById('data').textContent);
 const cv = document.getElementById('c'), g = cv.getContext('2d');
 const E = [[0,1],[0,2],[0,3],[0,4],[1,2],[2,3],[3,4],[4,1],[5,6],[6,7],[7,5]];
 let yaw = -0.9, pitch = 0.35, zoom = 1.0, drag = null;
 const leg = document.getElementById('legend');
 let hi = -1;
 D.cams.forEach((c, i) => {
  const card = document.createElement('div'); card.className = c.thumb ? 'card' : '';
  const d = document.createElement('div'); d.className = 'cam';
  const s = document.createElement('span'); s.className = 'sw'; s.style.background = c.colour;
  d.appendChild(s); d.appendChild(document.createTextNode(i + ': ' + c.name +
    ' (conf ' + c.confidence.toFixed(2) + ')' + (c.source ? ' \u00b7 box: ' + c.source : '')));
  card.appendChild(d);
  if (c.thumb) {
   const ph = document.createElement('div'); ph.className = 'ph';
   const im = document.createElement('img'); im.src = c.thumb; im.alt = c.name;
   ph.appendChild(im);
   if (c.box) {
    const b = document.createElement('div'); b.className = 'bx'; b.style.borderColor = c.colour;
    b.style.left = (100 * c.box[0]) + '%'; b.style.top = (100 * c.box[1]) + '%';
    b.style.width = (100 * (c.box[2] - c.box[0])) + '%';
    b.style.height = (100 * (c.box[3] - c.box[1])) + '%';
    ph.appendChild(b);
   }
   card.appendChild(ph);
   card.addEventListener('mouseenter', () => { hi = i; draw(); });
   card.addEventListener('mouseleave', () => { hi = -1; draw(); });
  }
  leg.appendChild(card);
 });
 function project(p, w, h) {
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const x = cy * p[0] - sy * p[1], y1 = sy * p[0] + cy * p[1];
  const y = cp * y1 - sp * p[2], z = sp * y1 + cp * p[2];
  const dist = 3.0 * D.radius, f = 0.9 * Math.min(w, h) * zoom;
  const s = f / Math.max(dist + y, 1e-3 * D.radius);
  return [w / 2 + s * x, h / 2 - s * z];
 }
 function draw() {
  const w = cv.width = cv.clientWidth * devicePixelRatio;
  const h = cv.height = cv.clientHeight * devicePixelRatio;
  g.clearRect(0, 0, w, h); g.lineWidth = 1.5 * devicePixelRatio;
  const o = project([0, 0, 0], w, h);
  g.fillStyle = '#999'; g.beginPath(); g.arc(o[0], o[1], 4 * devicePixelRatio, 0, 7); g.fill();
  D.cams.forEach((c, i) => {
   const P = c.points.map(p => project(p, w, h));
   g.globalAlpha = 0.15; g.fillStyle = c.colour; g.beginPath();
   [1, 2, 3, 4].forEach((k, j) => j ? g.lineTo(P[k][0], P[k][1]) : g.moveTo(P[k][0], P[k][1]));
   g.closePath(); g.fill(); g.globalAlpha = 1.0;
   g.strokeStyle = c.colour; g.lineWidth = (i === hi ? 4 : 1.5) * devicePixelRatio;
   g.beginPath();
   E.forEach(e => { g.moveTo(P[e[0]][0], P[e[0]][1]); g.lineTo(P[e[1]][0], P[e[1]][1]); });
   g.stroke();
   g.fillStyle = c.colour; g.font = (11 * devicePixelRatio) + 'px sans-serif';
   g.fillText(String(i), P[0][0] + 4, P[0][1] - 4);
  });
 }
 cv.addEventListener('mousedown', e => { drag = [e.clientX, e.clientY]; });
 window.addEventListener('mouseup', () => { drag = null; });
 window.addEventListener('mousemove', e => {
  if (!drag) return;
  yaw += (e.clientX - drag[0]) * 0.01;
  pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - drag[1]) * 0.01));
  drag = [e.clientX, e.clientY]; draw();
 });
 cv.addEventListener('wheel', e => {
  e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); draw();
 }, {passive: false});
 cv.addEventListener('dblclick', () => { yaw = -0.9; pitch = 0.35; zoom = 1.0; draw(); });
 window.addEventListener('resize', draw);
 draw();
})();
</script></body></html>
"""


def _thumb_uri(image: np.ndarray, quality: int = 80) -> str:
    """An (h, w, 3) uint8 thumbnail as a base64 JPEG data URI (keeps the page one file)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _photo_entry(cams: Cameras, i: int, thumbnails: Mapping[str, np.ndarray] | None,
                 boxes: Mapping[str, tuple[Sequence[float], str]] | None) -> dict:
    """Thumbnail URI, box in units of the photo size and its source for camera i (if known)."""
    name = cams.names[i]
    out: dict = {}
    if thumbnails is not None and name in thumbnails:
        out["thumb"] = _thumb_uri(thumbnails[name])
    if boxes is not None and name in boxes:
        box, source = boxes[name]
        w, h = float(cams.width[i]), float(cams.height[i])
        x1, y1, x2, y2 = (float(v) for v in box)
        out["box"] = [round(max(0.0, x1 / w), 4), round(max(0.0, y1 / h), 4),
                      round(min(1.0, x2 / w), 4), round(min(1.0, y2 / h), 4)]
        out["source"] = source
    return out


def viewer_data(cams: Cameras, scale: float | None = None,
                thumbnails: Mapping[str, np.ndarray] | None = None,
                boxes: Mapping[str, tuple[Sequence[float], str]] | None = None) -> dict:
    """The JSON the page embeds: per camera name, colour, confidence and 8 frustum points in
    plot axes (x, z, -y); `radius` bounds the scene. With thumbnails / boxes ({name: (box in
    photo pixels, source)}) also "thumb" (data URI), "box" (fractions of the photo), "source"."""
    s = default_scale(cams) if scale is None else float(scale)
    V, _, _ = frusta_mesh(cams, s, centre_marker=False)
    V = np.stack([V[:, 0], V[:, 2], -V[:, 1]], axis=1)
    cols = camera_colours(len(cams))
    radius = float(max(np.linalg.norm(V, axis=1).max(), 1e-6))
    return {
        "radius": radius,
        "cams": [
            {
                "name": name,
                "colour": "#" + "".join(f"{int(v):02x}" for v in cols[i]),
                "confidence": float(cams.confidence[i]),
                "points": np.round(V[i * VERTS_PER_CAMERA:(i + 1) * VERTS_PER_CAMERA], 6).tolist(),
                **_photo_entry(cams, i, thumbnails, boxes),
            }
            for i, name in enumerate(cams.names)
        ],
    }


def write_html(
    cams: Cameras, path: str | Path, scale: float | None = None, title: str = "relpose cameras",
    thumbnails: Mapping[str, np.ndarray] | None = None,
    boxes: Mapping[str, tuple[Sequence[float], str]] | None = None,
) -> Path:
    """Write the offline viewer page (atomically); returns the path. thumbnails: {name: (h, w, 3)
    uint8 photo}; boxes: {name: ([x1, y1, x2, y2] in photo pixels, source)}."""
    data = json.dumps(viewer_data(cams, scale, thumbnails, boxes)).replace("</", "<\\/")
    page = _PAGE.replace("__TITLE__", html_lib.escape(title)).replace("__DATA__", data)
    return write_text_atomic(path, page)
