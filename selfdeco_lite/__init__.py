"""selfdeco_lite: self-supervised monocular depth completion (SelfDeco, Choi et al. ICRA 2021), for teaching.

Modules mirror the notebooks: ``geometry`` (01), ``synthetic`` and ``io`` (data), ``viz`` (figures),
``nb`` (notebook set-up). ``import selfdeco_lite as sd`` then ``sd.geometry.project(...)``.
"""

from . import geometry, io, nb, synthetic, viz

__version__ = "0.1.0"
__all__ = ["geometry", "io", "nb", "synthetic", "viz", "__version__"]
