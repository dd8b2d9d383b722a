"""landmarks: visual place recognition with CALC landmark descriptors.

Pipeline, one module per step: proposals (BING boxes) -> crops -> encode (CALC) -> match
(mutual nearest neighbours) -> score (Sünderhauf et al.), with holistic CALC as the fallback.
"""
from calc_core.preprocess import InvalidImageError

from .config import ConfigError, CropConfig, MatchConfig, ProposalConfig, RecognizerConfig
from .database import DatabaseError, Match, PlaceDatabase, calibrate_threshold
from .images import load_image
from .recognizer import ImageDescription, PlaceRecognizer

__all__ = [
    "InvalidImageError", "ConfigError", "DatabaseError", "RecognizerConfig", "ProposalConfig", "CropConfig",
    "MatchConfig", "PlaceRecognizer", "ImageDescription", "PlaceDatabase", "Match", "calibrate_threshold",
    "load_image",
]
