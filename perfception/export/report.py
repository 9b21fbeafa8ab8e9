"""An ``index.html`` a person opens from disk (no server, no network): the
scene's figures, render | truth | error strips, a per-view PSNR plot, the
geometry views, and an interactive 3D view of the voxels (our own small
canvas viewer: drag to turn, wheel to zoom, a colour-mode switch; its data
is embedded in the page). A dataset gets a page of its scenes (thumbnail,
gate state, figures) linking to each scene's page.

The page records what its script did on ``<body>``: ``data-js-errors``
(uncaught errors), ``data-canvas-pixels`` (pixels the viewer drew) and, for
the turntable video, ``data-video-ready-state``, ``data-video-duration`` and
``data-video-error`` (a MediaError code), so a headless browser can check it.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..io import json_text, png_figure, write_text_atomic
from .geometry import VoxelPoints

MAX_VIEWER_POINTS = 20_000

_STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1200px}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}img{max-width:100%;image-rendering:auto}
.grid{display:flex;flex-wrap:wrap;gap:.5em}.grid figure{margin:0}.grid figcaption{font-size:.8em;color:#555}
canvas{border:1px solid #bbb;background:#fff;cursor:grab}.ok{color:#282}.bad{color:#b22}
"""

_VIEWER_JS = r"""
(function(){
  var data = JSON.parse(document.getElementById('points').textContent);
  var cv = document.getElementById('viewer'), ctx = cv.getContext('2d');
  var mode = Object.keys(data.colors)[0], yaw = 0.6, pitch = 0.5, zoom = 1.0, drag = null;
  var sel = document.getElementById('mode');
  Object.keys(data.colors).forEach(function(m){ var o = document.createElement('option'); o.text = m; sel.add(o); });
  sel.onchange = function(){ mode = sel.value; draw(); };
  function draw(){
    var w = cv.width, h = cv.height, n = data.xyz.length / 3, col = data.colors[mode];
    ctx.fillStyle = '#fff'; ctx.fillRect(0, 0, w, h);
    var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    var order = [], px = new Float32Array(n), py = new Float32Array(n), pz = new Float32Array(n);
    var s = zoom * 0.45 * Math.min(w, h) / data.radius;
    for (var i = 0; i < n; i++){
      var x = data.xyz[3*i] - data.center[0], y = data.xyz[3*i+1] - data.center[1], z = data.xyz[3*i+2] - data.center[2];
      var x1 = cy*x - sy*y, y1 = sy*x + cy*y;           // turn about z (up)
      var y2 = cp*y1 - sp*z, z2 = sp*y1 + cp*z;          // tilt
      px[i] = w/2 + s*x1; py[i] = h/2 - s*z2; pz[i] = y2; order.push(i);
    }
    order.sort(function(a, b){ return pz[b] - pz[a]; }); // far first
    var r = Math.max(1.5, s * data.voxel);
    for (var k = 0; k < n; k++){
      var j = order[k];
      ctx.fillStyle = 'rgb(' + col[3*j] + ',' + col[3*j+1] + ',' + col[3*j+2] + ')';
      ctx.fillRect(px[j] - r/2, py[j] - r/2, r, r);
    }
    var pix = ctx.getImageData(0, 0, w, h).data, filled = 0;
    for (var q = 0; q < pix.length; q += 4){ if (pix[q] < 250 || pix[q+1] < 250 || pix[q+2] < 250) filled++; }
    document.body.dataset.canvasPixels = filled;
  }
  cv.onmousedown = function(e){ drag = [e.clientX, e.clientY]; };
  window.onmouseup = function(){ drag = null; };
  cv.onmousemove = function(e){ if (!drag) return; yaw += (e.clientX - drag[0]) * 0.01;
    pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - drag[1]) * 0.01)); drag = [e.clientX, e.clientY]; draw(); };
  cv.onwheel = function(e){ e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); draw(); };
  draw();
})();
"""

_VIDEO_JS = r"""
(function(){
  var v = document.querySelector('video');
  if (!v) return;
  function rec(){ document.body.dataset.videoReadyState = v.readyState; document.body.dataset.videoDuration = v.duration; }
  v.addEventListener('loadeddata', rec); v.addEventListener('canplay', rec);
  v.addEventListener('error', function(){ document.body.dataset.videoError = v.error ? v.error.code : -1; });
  rec();
})();
"""

_ERRORS_JS = """document.body.dataset.jsErrors = 0;
window.onerror = function(){ document.body.dataset.jsErrors = Number(document.body.dataset.jsErrors) + 1; };"""


def viewer_data(points: VoxelPoints, colors: dict, seed: int = 0) -> dict:
    """The embedded point data: at most :data:`MAX_VIEWER_POINTS` voxels (a
    seeded sample), rounded positions, one colour array per mode."""
    n = len(points)
    idx = np.arange(n) if n <= MAX_VIEWER_POINTS else np.sort(np.random.default_rng(seed).choice(n, MAX_VIEWER_POINTS, replace=False))  # fmt: skip
    xyz = points.xyz[idx]
    lo, hi = (xyz.min(0), xyz.max(0)) if len(xyz) else (np.zeros(3), np.ones(3))
    return {
        "xyz": np.round(xyz, 4).ravel().tolist(),
        "center": ((lo + hi) / 2).tolist(),
        "radius": float(np.linalg.norm(hi - lo) / 2) or 1.0,
        "voxel": float(points.voxel_size),
        "colors": {k: np.asarray(v)[idx].astype(int).ravel().tolist() for k, v in colors.items()},
    }


def psnr_plot(path: Path, per_view: Sequence[dict]) -> None:
    """Held-out PSNR per view, a bar per view (PNG)."""
    names = [str(v["name"]) for v in per_view]
    with png_figure(path, (6, 2.6)) as (_, ax):
        ax.bar(range(len(names)), [v["psnr"] for v in per_view], color="#3b7dd8")
        ax.set_xticks(range(len(names)), names, rotation=90, fontsize=6)
        ax.set_ylabel("PSNR (dB)")
        ax.set_title("held-out views")


def _figure(src: str, caption: str, width: int | None = None) -> str:
    w = f' width="{width}"' if width else ""
    return f'<figure><img src="{html.escape(src)}"{w} alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}</figcaption></figure>'  # fmt: skip


def _table(rows: Sequence[tuple[str, str]]) -> str:
    return "<table>" + "".join(f'<tr><th class="l">{html.escape(k)}</th><td>{html.escape(v)}</td></tr>' for k, v in rows) + "</table>"  # fmt: skip


def _fmt(v) -> str:
    """A figure as text (escape it where it goes into the page: a value read
    from a status line or a file is text, never markup)."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.2f}"
    return str(v)


def _cell(v) -> str:
    return html.escape(_fmt(v))


def scene_report(out: Path, title: str, metrics: dict, points_data: dict, strips: Sequence[str], views: dict, extra: Sequence[tuple[str, str]] = (), psnr_png: str | None = None, turntable: str | None = None) -> Path:  # fmt: skip
    """Write ``out/index.html`` (paths are relative to ``out``)."""
    keys = ("psnr_mean", "ssim_mean", "lpips_mean", "lpips_alex_mean", "psnr_float_mean", "quantization_loss_db", "num_voxels", "resolution", "steps", "train_seconds", "train_views", "test_views", "file_bytes")  # fmt: skip
    rows = [(k, _fmt(metrics.get(k))) for k in keys if k in metrics] + list(extra)
    parts = [f"<h1>{html.escape(title)}</h1>", "<h2>Figures</h2>", _table(rows)]
    if psnr_png:
        parts += ["<h2>Per-view PSNR</h2>", _figure(psnr_png, "held-out PSNR per view")]
    if strips:
        parts += ["<h2>Held-out views: render | truth | error</h2>", '<div class="grid">']
        parts += [_figure(s, Path(s).stem) for s in strips]
        parts.append("</div>")
    parts += [
        "<h2>3D view</h2>",
        '<p>Drag to turn, wheel to zoom. Colour: <select id="mode"></select></p>',
        '<canvas id="viewer" width="720" height="480"></canvas>',
        f'<script type="application/json" id="points">{_script_json(points_data)}</script>',
    ]
    for mode, files in views.items():
        parts += [f"<h2>Geometry views: {html.escape(mode)}</h2>", '<div class="grid">']
        parts += [_figure(f, Path(f).stem, 240) for f in files]
        parts.append("</div>")
    if turntable:
        parts += ["<h2>Turntable</h2>", f'<video src="{html.escape(turntable)}" controls loop muted preload="auto" width="480"></video>']  # fmt: skip
    page = _page(title, "\n".join(parts), _VIEWER_JS + _VIDEO_JS)
    path = Path(out) / "index.html"
    write_text_atomic(path, page)
    return path


def dataset_report(out: Path, title: str, rows: Sequence[dict]) -> Path:
    """``out/index.html``: one row per scene (``id``, ``state``, ``reason``,
    ``psnr``, ``ssim``, ``lpips``, ``thumbnail``, ``link``; paths relative to ``out``)."""
    head = "<tr><th class='l'>scene</th><th class='l'>state</th><th>PSNR</th><th>SSIM</th><th>LPIPS-VGG</th><th>voxels</th><th class='l'>preview</th><th class='l'>why</th></tr>"  # fmt: skip
    body = []
    for r in rows:
        state = f'<span class="{"ok" if r["state"] == "done" else "bad"}">{html.escape(r["state"])}</span>'
        link = (
            f'<a href="{html.escape(r["link"])}">{html.escape(r["id"])}</a>' if r.get("link") else html.escape(r["id"])
        )
        thumb = f'<img src="{html.escape(r["thumbnail"])}" width="160">' if r.get("thumbnail") else ""
        body.append(
            f"<tr><td class='l'>{link}</td><td class='l'>{state}</td><td>{_cell(r.get('psnr'))}</td><td>{_cell(r.get('ssim'))}</td>"
            f"<td>{_cell(r.get('lpips'))}</td><td>{_cell(r.get('voxels'))}</td><td class='l'>{thumb}</td><td class='l'>{html.escape(r.get('reason') or '')}</td></tr>"
        )
    done = sum(r["state"] == "done" for r in rows)
    content = (
        f"<h1>{html.escape(title)}</h1><p>{done} of {len(rows)} scenes done.</p><table>{head}{''.join(body)}</table>"
    )
    path = Path(out) / "index.html"
    write_text_atomic(path, _page(title, content, ""))
    return path


def _script_json(data) -> str:
    """JSON to embed in a ``<script>`` element: ``<`` escaped, so no value
    (a class name, a file name) can close the element and start markup."""
    return json_text(data, indent=None).replace("<", "\\u003c")


def _page(title: str, body: str, script: str) -> str:
    return (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{_STYLE}</style></head>"
        f"<body><script>{_ERRORS_JS}</script>\n{body}\n<script>{script}</script></body></html>\n"
    )
