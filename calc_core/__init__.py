"""CALC: a tiny convolutional autoencoder trained unsupervised for loop closure (Merrill & Huang, 2018)."""
from .encoder import CalcEncoder, WeightsError, l2_normalize
from .hog import hog_descriptor
from .model import DESCRIPTOR_DIM, HOG_DIM, INPUT_HEIGHT, INPUT_WIDTH
from .preprocess import InvalidImageError
from .runtime import retain_freed_memory

__all__ = ["CalcEncoder", "WeightsError", "InvalidImageError", "hog_descriptor", "l2_normalize",
           "DESCRIPTOR_DIM", "HOG_DIM", "INPUT_HEIGHT", "INPUT_WIDTH", "retain_freed_memory"]
