"""selfdeco_lite: self-supervised monocular depth completion (SelfDeco, Choi et al. ICRA 2021), for teaching.

Modules mirror the notebooks: ``geometry`` (01), ``synthetic`` and ``io`` (data), ``viz`` (figures),
``nb`` (notebook set-up), ``warp`` (03), ``losses`` (04),
``metrics``, ``baselines``, ``evaluate``, ``real_data`` (08; ``download`` for the data scripts). ``import selfdeco_lite as sd`` then ``sd.geometry.project(...)``.
"""

from . import baselines, evaluate, geometry, io, losses, metrics, nb, real_data, synthetic, viz, warp

__version__ = "0.1.0"
__all__ = ["baselines", "evaluate", "geometry", "io", "losses", "metrics", "nb", "real_data", "synthetic", "viz", "warp",
           "__version__"]
