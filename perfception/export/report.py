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
import string
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..io import json_text, png_figure, write_text_atomic
from .geometry import VoxelPoints

MAX_VIEWER_POINTS = 20_000
#: the page's skeleton, style and scripts (files beside this module)
TEMPLATES = Path(__file__).with_name("templates")


def _template(name: str) -> str:
    return (TEMPLATES / name).read_text(encoding="utf-8")


def viewer_data(points: VoxelPoints, colors: dict, seed: int = 0) -> dict:
    """The embedded point data: at most :data:`MAX_VIEWER_POINTS` voxels (a
    seeded sample), rounded positions, one colour array per mode."""
    n = len(points)
    idx = (
        np.arange(n)
        if n <= MAX_VIEWER_POINTS
        else np.sort(np.random.default_rng(seed).choice(n, MAX_VIEWER_POINTS, replace=False))
    )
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
    img = f'<img src="{html.escape(src)}"{w} alt="{html.escape(caption)}">'
    return f"<figure>{img}<figcaption>{html.escape(caption)}</figcaption></figure>"


def _table(rows: Sequence[tuple[str, str]]) -> str:
    return (
        "<table>"
        + "".join(f'<tr><th class="l">{html.escape(k)}</th><td>{html.escape(v)}</td></tr>' for k, v in rows)
        + "</table>"
    )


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


def scene_report(
    out: Path,
    title: str,
    metrics: dict,
    points_data: dict,
    strips: Sequence[str],
    views: dict,
    extra: Sequence[tuple[str, str]] = (),
    psnr_png: str | None = None,
    turntable: str | None = None,
) -> Path:
    """Write ``out/index.html`` (paths are relative to ``out``)."""
    keys = (
        "psnr_mean",
        "ssim_mean",
        "lpips_mean",
        "lpips_alex_mean",
        "psnr_float_mean",
        "quantization_loss_db",
        "num_voxels",
        "resolution",
        "steps",
        "train_seconds",
        "train_views",
        "test_views",
        "file_bytes",
    )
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
        parts += [
            "<h2>Turntable</h2>",
            f'<video src="{html.escape(turntable)}" controls loop muted preload="auto" width="480"></video>',
        ]
    page = _page(title, "\n".join(parts), _template("viewer.js") + _template("video.js"))
    path = Path(out) / "index.html"
    write_text_atomic(path, page)
    return path


def dataset_report(out: Path, title: str, rows: Sequence[dict]) -> Path:
    """``out/index.html``: one row per scene (``id``, ``state``, ``reason``,
    ``psnr``, ``ssim``, ``lpips``, ``thumbnail``, ``link``; paths relative to ``out``)."""
    cols = (("l", "scene"), ("l", "state"), ("", "PSNR"), ("", "SSIM"), ("", "LPIPS-VGG"), ("", "voxels"))
    cols += (("l", "preview"), ("l", "why"))
    head = "<tr>" + "".join(f"<th class='{c}'>{t}</th>" if c else f"<th>{t}</th>" for c, t in cols) + "</tr>"
    body = []
    for r in rows:
        state = f'<span class="{"ok" if r["state"] == "done" else "bad"}">{html.escape(r["state"])}</span>'
        link = (
            f'<a href="{html.escape(r["link"])}">{html.escape(r["id"])}</a>' if r.get("link") else html.escape(r["id"])
        )
        thumb = f'<img src="{html.escape(r["thumbnail"])}" width="160">' if r.get("thumbnail") else ""
        body.append(
            f"<tr><td class='l'>{link}</td><td "
            f"class='l'>{state}</td><td>{_cell(r.get('psnr'))}</td><td>{_cell(r.get('ssim'))}</td>"
            f"<td>{_cell(r.get('lpips'))}</td><td>{_cell(r.get('voxels'))}</td><td class='l'>{thumb}</td><td "
            f"class='l'>{html.escape(r.get('reason') or '')}</td></tr>"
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
    return string.Template(_template("page.html")).substitute(
        title=html.escape(title), style=_template("report.css"), errors=_template("errors.js"), body=body, script=script
    )
