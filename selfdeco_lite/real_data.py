"""Deprecated: the NYUv2 and KITTI readers moved to :mod:`selfdeco_lite.datasets` (``nyuv2``, ``kitti``, ``mat5``).

Every old name still resolves for one release, with a ``DeprecationWarning`` naming its new home.
"""

from .utils import moved_names

__getattr__ = moved_names(__name__, {
    "NYU_K": "datasets.nyuv2:NYU_K",
    "NYU_SIZE": "datasets.nyuv2:NYU_SIZE",
    "NYU_RESIZE": "datasets.nyuv2:NYU_RESIZE",
    "NYU_CROP": "datasets.nyuv2:NYU_CROP",
    "NYU_MAX_DEPTH": "datasets.nyuv2:NYU_MAX_DEPTH",
    "NYU_NUM_LABELED": "datasets.nyuv2:NYU_NUM_LABELED",
    "NYU_NUM_TEST": "datasets.nyuv2:NYU_NUM_TEST",
    "read_nyuv2_labeled": "datasets.nyuv2:read_nyuv2_labeled",
    "nyuv2_labeled_count": "datasets.nyuv2:nyuv2_labeled_count",
    "write_nyuv2_labeled": "datasets.nyuv2:write_nyuv2_labeled",
    "read_mat5": "datasets.mat5:read_mat5",
    "read_nyuv2_split": "datasets.nyuv2:read_nyuv2_split",
    "nyuv2_protocol": "datasets.nyuv2:nyuv2_protocol",
    "nyuv2_sample_seed": "datasets.nyuv2:nyuv2_sample_seed",
    "read_nyuv2_h5": "datasets.nyuv2:read_nyuv2_h5",
    "convert_nyuv2_h5": "datasets.nyuv2:convert_nyuv2_h5",
    "KittiSelectionFrame": "datasets.kitti:KittiSelectionFrame",
    "kitti_selection_filename": "datasets.kitti:kitti_selection_filename",
    "find_kitti_val_selection": "datasets.kitti:find_kitti_val_selection",
    "list_kitti_val_selection": "datasets.kitti:list_kitti_val_selection",
    "read_kitti_selection_frame": "datasets.kitti:read_kitti_selection_frame",
    "list_kitti_dc_drives": "datasets.kitti:list_kitti_dc_drives",
    "convert_kitti_drive": "datasets.kitti:convert_kitti_drive",
})
