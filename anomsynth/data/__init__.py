"""Datasets and class tables: RUGD (and the procedural world written in its layout), RELLIS-3D."""

from anomsynth.data.classes import (
    RELLIS_CLASSES,
    RELLIS_OOD_CLASSES,
    RUGD_CLASSES,
    RUGD_ID,
    RUGD_OOD_CLASSES,
    RUGD_PALETTE,
    colors_to_labels,
    labels_to_colors,
    ood_class_ids,
    ood_mask,
)

__all__ = [
    "RELLIS_CLASSES", "RELLIS_OOD_CLASSES", "RUGD_CLASSES", "RUGD_ID", "RUGD_OOD_CLASSES",
    "RUGD_PALETTE", "colors_to_labels", "labels_to_colors", "ood_class_ids", "ood_mask",
]
