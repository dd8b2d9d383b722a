"""CALC: a tiny convolutional autoencoder trained unsupervised for loop closure (Merrill & Huang, 2018)."""
import os

# OpenCV refuses images above this many pixels from their header, before decoding (a 5 KB JPEG
# can declare 32767 x 32767). It reads the variable once, when cv2 is first imported, so it is
# set before anything here imports cv2; a value the user set wins.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(200_000_000))

from .encoder import CalcEncoder, WeightsError, l2_normalize
from .hog import hog_descriptor
from .model import DESCRIPTOR_DIM, HOG_DIM, INPUT_HEIGHT, INPUT_WIDTH
from .preprocess import InvalidImageError
from .runtime import retain_freed_memory

__all__ = ["CalcEncoder", "WeightsError", "InvalidImageError", "hog_descriptor", "l2_normalize",
           "DESCRIPTOR_DIM", "HOG_DIM", "INPUT_HEIGHT", "INPUT_WIDTH", "retain_freed_memory"]
