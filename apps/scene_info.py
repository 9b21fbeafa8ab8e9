#!/usr/bin/env python3
"""Print what a capture folder holds (format, frames, resolution, intrinsics, depth, skipped frames, conventions).

The program is perfception/apps/scene_info.py (also installed as `perfception scene-info`);
`--help` lists every option.
"""

from perfception.apps.scene_info import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
