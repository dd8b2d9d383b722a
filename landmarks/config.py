"""Typed configuration of the place recogniser; every field is an ablation knob or a user need.

Load from TOML with ``RecognizerConfig.from_toml(path)``; a file sets only what it changes (a
relative path in it is read from the file's folder), e.g.

    [proposals]
    n_landmarks = 50
    [matching]
    shape_term = false
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from calc_core.config import PATH_OPTION, ConfigError, from_dict, load_toml, to_dict

__all__ = ["ProposalConfig", "CropConfig", "MatchConfig", "VerifyConfig", "RecognizerConfig", "ConfigError"]


def _path_text(value):
    """A path option given as a Path (or any os.PathLike) as the text a TOML file would give."""
    return os.fspath(value) if isinstance(value, os.PathLike) else value


@dataclass
class ProposalConfig:
    """`[proposals]`: where landmark boxes come from (BING, or grid/random for ablations) and which
    are kept. Each option is explained beside it here and in configs/landmarks.toml."""

    # grid/random: does BING matter? bing_random: BING's best half, random boxes for the rest (ablations)
    source: Literal["bing", "grid", "random", "bing_random"] = "bing"
    # folder with ObjNessB2W8*.yml.gz; else LANDMARKS_BING_DIR, cache, download
    bing_dir: str | None = field(default=None, metadata=PATH_OPTION)
    allow_download: bool = True      # fetch the BING model once when found nowhere
    working_side: int = 320          # BING runs on the image shrunk so its longer side is this (speed)
    n_landmarks: int = 400           # boxes kept per image, best BING rank first (ablation: n_landmarks)
    min_side: float = 0.1            # box sides at least this fraction of the image's shorter side
    max_area: float = 0.8            # boxes covering more of the image are the holistic view, not landmarks
    max_aspect: float = 4.0          # drop boxes more elongated than this
    nms_iou: float = 0.5             # non-maximum suppression overlap (IoU) threshold
    # BING's input: as it is ("off"), its luminance histogram-equalised ("luma": so that night's
    # weak edges weigh as day's do), or the equalised gray image in all three channels ("gray")
    equalize: Literal["off", "luma", "gray"] = "off"
    seed: int = 0                    # for source = "random" and "bing_random"

    def __post_init__(self) -> None:   # a Path is a path too (stored as text, as a TOML file gives it)
        self.bing_dir = _path_text(self.bing_dir)

    @property
    def uses_bing(self) -> bool:
        """Whether these boxes need the BING model files."""
        return self.source in ("bing", "bing_random")

    def validate(self) -> None:
        # upper bounds: beyond them a value is a typo that would exhaust memory, not a setting
        if not 1 <= self.n_landmarks <= 10_000:
            raise ValueError("option 'n_landmarks' must be in [1, 10000]")
        if not 32 <= self.working_side <= 8192:
            raise ValueError("option 'working_side' must be in [32, 8192]")
        if not 0 <= self.seed < 2**32:
            raise ValueError("option 'seed' must be in [0, 2^32)")
        if not 0 <= self.min_side < 1 or not 0 < self.max_area <= 1:
            raise ValueError("options 'min_side' in [0, 1) and 'max_area' in (0, 1] required")
        if self.max_aspect < 1:
            raise ValueError("option 'max_aspect' must be >= 1")
        if not 0 < self.nms_iou <= 1:
            raise ValueError("option 'nms_iou' must be in (0, 1]")


@dataclass
class CropConfig:
    """`[crops]`: how a box becomes a crop descriptor (aspect, equalisation, per-image centring,
    landmark whitening). Each option is explained beside it here and in configs/landmarks.toml."""

    # "stretch": resize the box to 160x120 whatever its shape; "expand": grow the box to 4:3
    # first (inside the image where possible) so landmarks are not distorted.
    aspect: Literal["stretch", "expand"] = "stretch"
    # equalise the full image before cropping: as the crop weights were trained ("encoder": global
    # histogram equalisation, CLAHE then global, or none), "on" (global) or "off"
    equalize: Literal["encoder", "on", "off"] = "encoder"
    # subtract the image's mean landmark descriptor from each (then re-normalise): what all of an
    # image's crops share is largely its condition (night, season), not its place
    centre: bool = True
    # then apply the crop weights' landmark whitening, when they carry one fitted on crops centred
    # as these are (`python -m landmarks whiten-crops`; the bundled file does, on centred crops):
    # a fixed linear map learned on training photos' crops
    whiten: bool = True

    def validate(self) -> None:
        pass


@dataclass
class MatchConfig:
    """`[matching]`: how two images are scored (method, fusion, normalisation) and how a map is
    searched (shortlist, index, storage). Each option is explained beside it here and in
    configs/landmarks.toml."""

    # the default is the method best across viewpoint and appearance change (MODEL_CARD.md, README)
    method: Literal["landmarks", "holistic", "fusion"] = "fusion"
    cross_check: bool = True         # keep only mutual nearest neighbours
    shape_term: bool = True          # Sünderhauf's box-shape penalty on the cosine distance
    normalization: Literal["sqrt", "query", "none"] = "sqrt"  # 1/sqrt(na nb), 1/na, or raw sum
    # method "fusion" on per-query z-scores of both cues: "zscore" = fusion_weight * landmarks +
    # (1 - fusion_weight) * holistic; "confidence" = each cue weighted, per query, by how far its
    # best image stands out (its top z-score), so the cue sure of this query leads (fusion_weight
    # unused); "zmax" = per image the larger of the two; "raw" = the weighted sum of raw scores
    fusion_rule: Literal["zmax", "zscore", "confidence", "raw"] = "zscore"
    fusion_weight: float = 0.5
    # over which images fusion takes the holistic cue's mean and deviation: "scored" = the images
    # landmark-scored (the shortlist when there is one), "map" = every stored image, so that a
    # shortlist (the holistic top K, a truncated tail) does not inflate the holistic z-scores
    fusion_moments: Literal["scored", "map"] = "scored"
    # per-query normalisation, so that thresholds mean the same for every query: "zscore" turns
    # a query's scores into standard deviations above its mean over the database
    query_norm: Literal["none", "zscore"] = "none"
    # what a mutual match counts: its score term less the query landmark's mean term over the
    # other images scored (the shortlist, or the map), not below 0 ("mean"), so a landmark that
    # matches every image alike (sky, road) counts little; or the term as it is ("none", before
    # 2026-12-18; ablation match_baseline, docs/ablations.md)
    match_baseline: Literal["none", "mean"] = "mean"
    min_landmarks: int = 5           # fewer proposals than this -> holistic fallback
    # two-stage query for large maps: landmark-score only the top `shortlist` images by holistic
    # cosine (0 = always exhaustive). Databases up to this size are scored exhaustively anyway.
    # 500 since 2026-12-18 (100 before; ablation shortlist_mean, docs/ablations.md): with 400
    # landmarks scoring every image of a 200-image map took 1.5-1.9x the time of 100, far less than
    # describing the query, and the chance baseline and z-scores over a short list of look-alikes
    # cost recall across night. configs/realtime.toml keeps 100 for speed on large maps.
    shortlist: int = 500
    # how query() finds that shortlist (landmarks/shortlist.py): "numpy" = exact, every stored
    # image's holistic cosine; "faiss_flat" = the same inside FAISS; "faiss_hnsw" = an approximate
    # graph index whose time barely grows with the map (for maps of ~100k images and more). The
    # FAISS ones need faiss-cpu; an index is built on the first query and after additions
    shortlist_index: Literal["numpy", "faiss_flat", "faiss_hnsw"] = "numpy"
    hnsw_m: int = 32                 # graph neighbours per image: more = higher recall, memory, build time
    # candidates kept while searching (at least `shortlist`): more = higher recall, slower; at 1M
    # synthetic images 512 finds 98 % of the exact shortlist of 100, 128 only 86 % (docs/scale.md)
    hnsw_ef_search: int = 512
    # how the database stores landmark descriptors: "float16" (scored in float32: exact) or
    # "int8" with one scale per descriptor (half the memory and a faster integer product; the
    # quantisation changes scores slightly, measured by eval.bench)
    storage: Literal["float16", "int8"] = "float16"

    def validate(self) -> None:
        if not 0 <= self.fusion_weight <= 1:
            raise ValueError("option 'fusion_weight' must be in [0, 1]")
        if self.min_landmarks < 0:
            raise ValueError("option 'min_landmarks' must be >= 0")
        if self.shortlist < 0:
            raise ValueError("option 'shortlist' must be >= 0 (0 = exhaustive)")
        if not 4 <= self.hnsw_m <= 256:
            raise ValueError("option 'hnsw_m' must be in [4, 256]")
        if not 1 <= self.hnsw_ef_search <= 65_536:
            raise ValueError("option 'hnsw_ef_search' must be in [1, 65536]")
        if self.shortlist_index != "numpy":
            # imported here: shortlist imports score, which imports this module
            from .shortlist import load_faiss
            load_faiss()   # a missing FAISS is a config error now, not at the first query


@dataclass
class VerifyConfig:
    """`[verification]`: spatial verification of landmark matches (verify.py). Each option is
    explained beside it here and in configs/landmarks.toml."""

    # spatial verification (verify.py): a pair's landmark score counts in full only the matches that
    # agree on one shift-and-scale placement of the boxes; off = every mutual match counts (ablation)
    enabled: bool = True
    position_tolerance: float = 0.1  # box centre error allowed, as a fraction of the image diagonal
    scale_tolerance: float = 2.0     # a match's box size ratio must differ from the model's by less than this factor
    # what a match that disagrees with the placement still counts, as a fraction of its score term:
    # 0 = nothing (hard verification), 1 = in full (the scores of verification off; inliers are
    # still counted, and loops still need LoopConfig.min_inliers of them)
    inconsistent_weight: float = 0.1

    def validate(self) -> None:
        if not self.position_tolerance > 0:
            raise ValueError("option 'position_tolerance' must be > 0")
        if not self.scale_tolerance > 1:
            raise ValueError("option 'scale_tolerance' must be > 1")
        if not 0 <= self.inconsistent_weight <= 1:
            raise ValueError(f"option 'inconsistent_weight' must be in [0, 1], got {self.inconsistent_weight}")


@dataclass
class RecognizerConfig:
    """The whole recogniser: weights, precision and the four sections above; ``from_toml(path)``
    reads a TOML file (configs/landmarks.toml lists every option at its default), ``to_dict()``
    is what a map records. Bad values are a ConfigError naming the option."""

    # CALC weights for the landmark crops; None = the bundled crop weights
    weights: str | None = field(default=None, metadata=PATH_OPTION)
    # CALC weights for whole images. None: the bundled holistic weights when `weights` is unset too,
    # else `weights` (one file describes both, as an experiment with one network expects)
    holistic_weights: str | None = field(default=None, metadata=PATH_OPTION)
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    crops: CropConfig = field(default_factory=CropConfig)
    matching: MatchConfig = field(default_factory=MatchConfig)
    verification: VerifyConfig = field(default_factory=VerifyConfig)

    def __post_init__(self) -> None:
        self.weights, self.holistic_weights = _path_text(self.weights), _path_text(self.holistic_weights)

    def validate(self) -> None:
        if self.matching.min_landmarks > self.proposals.n_landmarks:   # every pair would be a fallback
            raise ValueError(f"[matching] min_landmarks = {self.matching.min_landmarks} is more than [proposals] "
                             f"n_landmarks = {self.proposals.n_landmarks}: no image could be landmark-matched")
        if self.matching.storage == "int8" and self.crops.centre:
            raise ValueError("[matching] storage = 'int8' stores non-negative descriptors only, and centred "
                             "landmarks have negative values: set [crops] centre = false with it")

    @classmethod
    def from_toml(cls, path: str | Path) -> "RecognizerConfig":
        return load_toml(cls, path)

    @classmethod
    def from_flag(cls, path: str | None) -> "RecognizerConfig":
        """The config a ``--config`` flag names, or the defaults when it is not given (an empty
        path is the caller's to refuse: landmarks.cli.refuse_empty_paths)."""
        return cls() if path is None else cls.from_toml(path)

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> "RecognizerConfig":
        return from_dict(cls, data, source)

    def to_dict(self) -> dict:
        return to_dict(self)
