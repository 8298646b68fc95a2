"""dpcgjax: DPCG-Net dense point cloud completion in JAX/Flax.

The notebook API lives here; see README.md.
"""

__version__ = "0.1.0"
