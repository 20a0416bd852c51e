"""panotaichi: online panoptic RGB-D Gaussian SLAM (PanoSLAM) on Taichi splatting kernels."""

__version__ = "0.1.0"
