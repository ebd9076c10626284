"""Frames, dataset loaders and the synthetic urban RGB-D generator."""

from qguide.data.datasets import (
    SPLITS,
    FrameDataset,
    FrameFiles,
    load_paired_glob,
    load_reference_split,
    split_by_ranges,
    stack_frames,
)
from qguide.data.frame import Frame, valid_mask
from qguide.data.io import read_depth, read_rgb, write_depth, write_rgb

__all__ = [
    "SPLITS",
    "Frame",
    "FrameDataset",
    "FrameFiles",
    "load_paired_glob",
    "load_reference_split",
    "read_depth",
    "read_rgb",
    "split_by_ranges",
    "stack_frames",
    "valid_mask",
    "write_depth",
    "write_rgb",
]
