"""Print what a capture folder holds (format, frames, resolution, intrinsics, depth, skipped frames, conventions).

python apps/scene_info.py PATH [--json] [--depth-encoding mm|sun3d]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from perfception.cli import ConfigOptions, count_type, run_app
from perfception.geometry.readers import SourceConfig, open_source
from perfception.geometry.summary import format_summary, summarize

SOURCE = ConfigOptions(SourceConfig, positional=("path",), title="capture")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    SOURCE.add_to(ap, SourceConfig(Path(".")))
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument(
        "--depth-samples",
        type=count_type("--depth-samples", hi=10_000),
        default=8,
        help="frames read for depth statistics (default: 8)",
    )
    args = ap.parse_args(argv)
    scene = open_source(SOURCE.build(args, SourceConfig(Path("."))))
    summary = summarize(scene, args.depth_samples)
    if args.json:
        print(json.dumps(summary.to_json(), indent=1))
    else:
        print(format_summary(summary))
    return 0


if __name__ == "__main__":
    run_app(main)
