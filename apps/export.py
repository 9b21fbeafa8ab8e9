#!/usr/bin/env python3
"""Export a fitted scene (or a whole dataset) for inspection: points, mesh, background, views, turntable, report.

The program is perfception/apps/export.py (also installed as `perfception export`);
`--help` lists every option.
"""

from perfception.apps.export import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
