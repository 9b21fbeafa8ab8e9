"""What a fit will hold in memory, estimated before anything is allocated,
so that a size typed wrong (``--resolution 2000``, ``--image-size
100000x100000``, a huge ``--batch-size``) or read from a damaged file ends
in one line that gives the estimate (:func:`perfception.resources.require_memory`).

The estimates count what is certain: the training images' cache, the
initial voxels with their gradients and RMSProp state, the links of the
finest grid the schedule reaches (a dense int32 R^3 array) and a batch's
rays. How many voxels survive an upsample depends on the scene and is not
guessed; ``bench/fit_memory.py`` measures a whole fit.
"""

from __future__ import annotations

from ...resources import require_memory

#: bytes a fit holds per voxel: density and 27 SH (float32), their gradients
#: and RMSProp's squares (3 x 112), and the int64 coordinates (24)
FIT_BYTES_PER_VOXEL = 3 * 28 * 4 + 3 * 8
#: bytes per cell of the dense structures over R^3: int32 links and the
#: kernel's occupancy bytes
GRID_BYTES_PER_CELL = 5
#: bytes a training ray costs in a step, with room (origin, direction, target,
#: background, colour, transmittance, the sampler's pixel indices)
RAY_BYTES = 256
#: bytes per pixel of a cached training image (RGB uint8 and a mask byte)
IMAGE_BYTES_PER_PIXEL = 4


def grid_bytes(resolution: int, voxels: int) -> int:
    """A grid of ``voxels`` voxels at ``resolution``^3 under optimisation."""
    return GRID_BYTES_PER_CELL * int(resolution) ** 3 + FIT_BYTES_PER_VOXEL * int(voxels)


def check_image_memory(frames: int, size: tuple[int, int], what: str = "the training images") -> None:
    """Refuse an image cache that cannot fit (``frames`` images of ``size``)."""
    w, h = size
    require_memory(
        frames * w * h * IMAGE_BYTES_PER_PIXEL,
        f"{what} ({frames} at {w}x{h} pixels)",
        fix="give a smaller ${image_size} (or ${max_image_side})",
    )


def check_fit_memory(config, train, occupancy=None) -> None:
    """Refuse a fit whose start cannot fit: the initial voxels (every voxel of
    a dense cube, or the init grid's), the finest grid's links and a batch."""
    r0 = config.grid.resolution
    finest = r0 * 2 ** len(config.grid.upsample_steps)
    dense = config.grid.init == "dense" or (config.grid.init == "auto" and occupancy is None)
    voxels = r0**3 if dense else (len(occupancy.indices) if occupancy is not None else 0)
    require_memory(
        grid_bytes(r0, voxels) + GRID_BYTES_PER_CELL * finest**3,
        f"a {r0}^3 grid of {voxels:,} voxels (upsampled to {finest}^3)",
        fix="give a smaller ${resolution}, or fewer ${upsample_steps}",
    )
    require_memory(
        config.optim.batch_size * RAY_BYTES,
        f"a batch of {config.optim.batch_size:,} rays",
        fix="give a smaller ${batch_size}",
    )
