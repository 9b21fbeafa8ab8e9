#!/usr/bin/env python3
"""Generate a deterministic synthetic scene.

The program is perfception/apps/make_synthetic.py (also installed as `perfception make-synthetic`);
`--help` lists every option.
"""

from perfception.apps.make_synthetic import main
from perfception.cli import run_app

if __name__ == "__main__":
    run_app(main)
