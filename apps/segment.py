#!/usr/bin/env python3
"""3D semantic segmentation on Plenoxel voxels (or labelled point clouds).

The program is perfception/apps/segment.py (also installed as `perfception segment`);
`--help` lists every option.
"""

from perfception.apps.segment import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
