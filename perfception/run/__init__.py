"""The run layer: what every long job shares.

* :mod:`.folder`: output folders: the ownership marker, claiming a folder,
  refusing one that holds someone else's files or the input, replacing a
  whole folder atomically. Torch-free (the geometry stage uses it).
* :mod:`.output`: a folder while a program writes it: the record of the
  files perfception wrote there (only those are replaced or removed), the
  one writer's lock, complete or half-written, and the guard that
  :mod:`perfception.io` calls around every write (no write through a link).
* :mod:`.state`: state files (checkpoints, models): tensors and plain values
  only, written atomically and loaded with ``weights_only=True``.

Nothing here is imported by ``import perfception.run``: each module is
imported where it is used, so the torch-free stages stay torch-free.
"""
