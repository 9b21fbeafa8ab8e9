"""The dataset's own figures: ``stats.json``, ``stats.md`` (the paper's
dataset table in our numbers) and PNG plots (held-out PSNR and time per
scene), from the index and the status file.

Compression is ``1 - dataset bytes / source bytes`` with the dataset bytes
counted two ways: the scene files alone (the paper's figure: its 96.4 % for
CO3D compares the Plenoxel files with the videos' frames) and the whole
scene folders (renders, labels and logs of the build included).
"""

from __future__ import annotations

import statistics
from pathlib import Path

from ..io import png_figure, write_json_atomic, write_text_atomic
from .layout import DatasetLayout
from .status import StatusLog

THRESHOLDS_DB = (15, 20, 25)


def dataset_stats(layout: DatasetLayout, index: dict) -> dict:
    """Counts, frames, bytes and quality of the done scenes (overall and per kind)."""
    latest = StatusLog(layout.status).latest()
    states: dict = {}
    for r in latest.values():
        states[r.state] = states.get(r.state, 0) + 1
    out = {"states": states, "pending": len(index.get("pending", [])), "all": _summary(index["scenes"])}
    kinds = sorted({s["kind"] for s in index["scenes"]})
    out["per_kind"] = {k: _summary([s for s in index["scenes"] if s["kind"] == k]) for k in kinds}
    return out


def _summary(scenes: list) -> dict:
    ms = [s["metrics"] for s in scenes]
    psnr = [m["psnr"] for m in ms if m.get("psnr") is not None]
    ssim = [m["ssim"] for m in ms if m.get("ssim") is not None]
    lpips = [m["lpips"] for m in ms if m.get("lpips") is not None]
    secs = [m["seconds"] for m in ms if m.get("seconds") is not None]
    src = sum(m.get("source_bytes") or 0 for m in ms)
    files = sum(m.get("scene_bytes") or 0 for m in ms)
    folders = sum(m.get("folder_bytes") or 0 for m in ms)
    return {
        "scenes": len(scenes),
        "frames": sum(m.get("frames_usable") or 0 for m in ms),
        "source_bytes": src,
        "scene_file_bytes": files,
        "folder_bytes": folders,
        "compression": 1 - files / src if src else None,
        "compression_folders": 1 - folders / src if src else None,
        "psnr_mean": statistics.fmean(psnr) if psnr else None,
        "psnr_median": statistics.median(psnr) if psnr else None,
        "ssim_mean": statistics.fmean(ssim) if ssim else None,
        "ssim_median": statistics.median(ssim) if ssim else None,
        "lpips_mean": statistics.fmean(lpips) if lpips else None,
        "lpips_median": statistics.median(lpips) if lpips else None,
        **{f"share_above_{t}db": (sum(p >= t for p in psnr) / len(psnr) if psnr else None) for t in THRESHOLDS_DB},
        "seconds_mean": statistics.fmean(secs) if secs else None,
        "seconds_median": statistics.median(secs) if secs else None,
        "seconds_total": sum(secs),
    }


def write_stats(layout: DatasetLayout, index: dict) -> dict:
    """``stats.json``, ``stats.md``, ``psnr.png`` and ``seconds.png``."""
    stats = dataset_stats(layout, index)
    write_json_atomic(layout.root / "stats.json", stats)
    write_text_atomic(layout.root / "stats.md", stats_markdown(stats))
    _plots(layout.root, index["scenes"])
    return stats


def _fmt(v, kind: str = "") -> str:
    if v is None:
        return "-"
    if kind == "bytes":
        for unit, f in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
            if v >= f:
                return f"{v / f:.1f} {unit}"
        return f"{v} B"
    if kind == "%":
        return f"{100 * v:.1f} %"
    if kind == "lpips":
        return f"{v:.3f}"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def stats_markdown(stats: dict) -> str:
    """The dataset table (the paper's Table 1/2 columns) and the outcomes."""
    rows = [("all", stats["all"])] + list(stats["per_kind"].items())
    head = ("scenes", "kind", "frames", "source", "scene files", "compression", "folders", "PSNR mean / median")
    head += ("SSIM mean", "LPIPS-VGG mean / median", ">= 15 / 20 / 25 dB", "s per scene")
    lines = ["# Dataset statistics", "", _row(head), "|" + "---|" * len(head)]
    for name, s in rows:
        cells = (s["scenes"], name, s["frames"], _fmt(s["source_bytes"], "bytes"), _fmt(s["scene_file_bytes"], "bytes"))
        cells += (_fmt(s["compression"], "%"), _fmt(s["folder_bytes"], "bytes"))
        cells += (f"{_fmt(s['psnr_mean'])} / {_fmt(s['psnr_median'])}", _fmt(s["ssim_mean"]))
        cells += (f"{_fmt(s.get('lpips_mean'), 'lpips')} / {_fmt(s.get('lpips_median'), 'lpips')}",)
        cells += (" / ".join(_fmt(s[f"share_above_{t}db"], "%") for t in THRESHOLDS_DB), _fmt(s["seconds_mean"]))
        lines.append(_row(cells))
    states = ", ".join(f"{k} {v}" for k, v in sorted(stats["states"].items())) or "none"
    lines += ["", f"Outcomes: {states}; not yet built: {stats['pending']}.", ""]
    return "\n".join(lines)


def _plots(root: Path, scenes: list) -> None:
    for name, key, xlabel in (
        ("psnr.png", "psnr", "held-out PSNR (dB)"),
        ("seconds.png", "seconds", "seconds per scene"),
    ):
        values = [s["metrics"][key] for s in scenes if s["metrics"].get(key) is not None]
        with png_figure(root / name, (5, 3)) as (_, ax):
            if values:
                ax.hist(values, bins=min(30, max(5, len(values))), color="#3b7dd8")
            if key == "psnr":
                for t in THRESHOLDS_DB:
                    ax.axvline(t, color="#999", lw=0.8, ls="--")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("scenes")
            ax.set_title(f"{len(values)} scenes")
