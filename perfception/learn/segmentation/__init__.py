"""3D semantic segmentation on voxels: data, augmentations, training, metrics."""
