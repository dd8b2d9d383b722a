"""landmarks: visual place recognition with CALC landmark descriptors.

Pipeline, one module per step: proposals (BING boxes) -> crops -> encode (CALC) -> match
(mutual nearest neighbours) -> score (Sünderhauf et al.) -> verify (one placement of the boxes),
with holistic CALC as the fallback; sequence matching (and relocalising a stream with it) and online loop closure on top; maps
larger than memory as shards (``shards``), built in parallel by ``build``.
"""
from calc_core.preprocess import InvalidImageError

from .config import ConfigError, CropConfig, MatchConfig, ProposalConfig, RecognizerConfig, VerifyConfig
from .database import DatabaseError, DuplicateKeyError, Match, PlaceDatabase, calibrate_threshold
from .download import DownloadError
from .images import load_image
from .loops import LoopClosure, LoopConfig, LoopDetector
from .proposals import BingModelError
from .recognizer import ImageDescription, PlaceRecognizer
from .sequence import SequenceRelocaliser, sequence_scores
from .shards import ShardedMap, write_sharded

__all__ = [
    "InvalidImageError", "ConfigError", "DatabaseError", "DuplicateKeyError", "BingModelError", "DownloadError",
    "RecognizerConfig", "ProposalConfig", "CropConfig", "MatchConfig", "VerifyConfig", "PlaceRecognizer",
    "ImageDescription", "PlaceDatabase", "Match", "calibrate_threshold", "load_image", "LoopDetector",
    "LoopConfig", "LoopClosure", "sequence_scores", "SequenceRelocaliser", "ShardedMap", "write_sharded",
]
