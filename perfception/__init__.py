"""perfception: posed images and RGB-D scans to Plenoxel radiance-field
datasets, and perception (classification, 3D semantic segmentation) on them.

Subpackages are pipeline stages: :mod:`perfception.geometry` (cameras,
readers, depth, labels, synthetic scenes), :mod:`perfception.radiance`
(Plenoxel fitting and rendering) and :mod:`perfception.learn` (sparse
convolution and networks).
"""

__version__ = "0.1.0"

import os as _os

if _os.environ.get("PERFCEPTION_CODE_LOG"):  # a benchmark's record asks which files ran (bench/report.py)
    from ._code_log import start as _start

    _start(_os.environ["PERFCEPTION_CODE_LOG"])
