"""wnm3d: train and evaluate WNM-3D, a world navigation model, on an embedded benchmark or at paper scale."""

__version__ = "0.1.0"
