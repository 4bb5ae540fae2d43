"""wnm3d: train and evaluate WNM-3D, a world navigation model, on an embedded benchmark or at paper scale."""

from .kernel_cache import use_source_keyed_cache

__version__ = "0.1.0"

use_source_keyed_cache()  # before any kernel module is imported: see kernel_cache
