"""selfdeco_lite: self-supervised monocular depth completion (SelfDeco, Choi et al. ICRA 2021), for teaching.

Modules mirror the notebooks: ``geometry`` (01), ``synthetic`` and ``io`` (data), ``viz`` (figures),
``nb`` (notebook set-up), ``keypoints`` and ``pose`` (02), ``warp`` (03), ``losses`` (04),
``sparse_conv`` (05), ``pac`` and ``model`` (06), ``data`` and ``train`` (07),
``metrics``, ``baselines``, ``evaluate``, ``real_data`` (08; ``download`` for the data scripts); ``sample_data``:
a 36-frame real indoor sequence shipped with the package; ``pretrained``: the shipped
synthetic-rooms model (07, 08). ``import selfdeco_lite as sd`` then ``sd.geometry.project(...)``.
"""

from . import (baselines, data, evaluate, geometry, io, keypoints, losses, metrics, model, nb, pac, pose, pretrained, real_data,
               sample_data, sparse_conv, synthetic, train, viz, warp)

__version__ = "0.1.0"
__all__ = ["baselines", "data", "evaluate", "geometry", "io", "keypoints", "losses", "metrics", "model", "nb", "pac",
           "pose", "pretrained", "real_data", "sample_data", "sparse_conv", "synthetic", "train", "viz", "warp", "__version__"]
