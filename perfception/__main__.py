"""``python -m perfception PROGRAM [options]``: the ``perfception`` command."""

from .apps import main

main()
