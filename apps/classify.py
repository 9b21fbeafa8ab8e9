#!/usr/bin/env python3
"""Classify fitted object scenes: 3D on their voxels, 2D on their renders (with background augmentation).

The program is perfception/apps/classify.py (also installed as `perfception classify`);
`--help` lists every option.
"""

from perfception.apps.classify import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
