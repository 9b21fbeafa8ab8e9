#!/usr/bin/env python3
"""Convert scenes between perfception and svox2 / PeRFception's releases (both ways).

The program is perfception/apps/convert.py (also installed as `perfception convert`);
`--help` lists every option.
"""

from perfception.apps.convert import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
