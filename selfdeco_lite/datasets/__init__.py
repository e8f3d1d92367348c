"""Real datasets' own formats: what no notebook builds from scratch, but researchers need to reach NYUv2 and KITTI.

* :mod:`~selfdeco_lite.datasets.nyuv2` -- the labeled ``.mat`` (v7.3 / HDF5), ``splits.mat``, the evaluation
  protocol's crop, the sparse-to-dense HDF5 archive and its converter to sequence folders.
* :mod:`~selfdeco_lite.datasets.kitti` -- raw Velodyne scans and calibration, the depth-completion
  ``val_selection_cropped`` files, raw drives + annotated depth -> sequence folders.
* :mod:`~selfdeco_lite.datasets.mat5` -- a minimal MATLAB v5 reader (for ``splits.mat``).
* :mod:`~selfdeco_lite.datasets.imagenet` -- torchvision's ImageNet ResNet weights: the cache, the hash check,
  what ``imagenet_weights="auto"`` resolves to.
* :mod:`~selfdeco_lite.datasets.download` -- resumable, verified downloads and safe archive extraction, used by
  ``data_scripts/`` (nothing in the library downloads by itself).

Everything converts into the package's sequence folder (:mod:`selfdeco_lite.io`), which the rest of the library
reads. Notebook: 08_evaluation_nyuv2_kitti (both benchmarks on files in the official formats).
"""

from . import download, imagenet, kitti, mat5, nyuv2

__all__ = ["download", "imagenet", "kitti", "mat5", "nyuv2"]
