"""Step 3 (encode) and the recogniser that runs proposals -> crops -> encode on one image."""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from calc_core import DESCRIPTOR_DIM, CalcEncoder, l2_normalize
from calc_core.config import check as check_config
from calc_core.preprocess import Equalize, InvalidImageError, equalize_gray, resize, to_gray, to_uint8

from .config import RecognizerConfig
from .crops import crop_landmarks
from .images import load_image
from .proposals import BingProposer, box_sizes, find_bing_dir, propose


def centre_landmarks(landmarks: np.ndarray) -> np.ndarray:
    """Each landmark descriptor minus the image's mean landmark descriptor, L2-normalised again.
    A lone landmark becomes all zeros (cosine 0 with everything, a term of at most 0), two become
    exact opposites; images with fewer than ``min_landmarks`` (default 5) use the fallback anyway."""
    return l2_normalize(landmarks - landmarks.mean(axis=0, keepdims=True))


def whiten_landmarks(landmarks: np.ndarray, whitening) -> np.ndarray:
    """The crop weights' landmark whitening of each descriptor (N, 1064) -> (N, d), L2-normalised
    again (d = the whitening's dimensions, 128 for the bundled file); an all-zero descriptor (a
    lone centred landmark) stays all zeros, so it still matches nothing."""
    if not len(landmarks):
        return np.zeros((0, whitening.matrix.shape[1]), np.float32)
    out = whitening.apply(landmarks)
    out[~np.any(landmarks, axis=1)] = 0.0
    return out


@dataclass
class ImageDescription:
    """Everything the matcher needs about one image."""

    boxes: np.ndarray       # (N, 4) float32 x0, y0, x1, y1 in image pixels, best proposal first
    landmarks: np.ndarray   # (N, D) float32, L2-normalised CALC descriptors of the crops (D: the
    #                         recogniser's landmark_dim, 1064 or the landmark whitening's 128)
    holistic: np.ndarray    # (1064,) float32, L2-normalised CALC descriptor of the whole image
    image_size: tuple[int, int]  # (width, height)
    timings_ms: dict = field(default_factory=dict, compare=False)

    @property
    def n_landmarks(self) -> int:
        return len(self.boxes)

    @property
    def box_sizes(self) -> np.ndarray:
        return box_sizes(self.boxes)


class PlaceRecognizer:
    """Describes images: BING boxes, one batched CALC forward over all crops, holistic CALC.

    Whole images go through ``holistic_encoder``: by default the bundled holistic weights, which
    describe whole images better than the crop weights do (calc_core/MODEL_CARD.md). When the
    crop encoder is chosen (``encoder`` or config ``weights``) and the holistic one is not
    (``holistic_encoder`` or config ``holistic_weights``), that one encoder describes both."""

    def __init__(self, config: RecognizerConfig | None = None, encoder: CalcEncoder | None = None,
                 holistic_encoder: CalcEncoder | None = None):
        self.config = config or RecognizerConfig()
        check_config(self.config, "RecognizerConfig")   # one built in Python is checked as a file's is
        precision = self.config.precision
        crops_chosen = encoder is not None or bool(self.config.weights)
        if encoder is None:
            encoder = (CalcEncoder.from_file(self.config.weights, precision=precision)
                       if self.config.weights else CalcEncoder.pretrained(precision=precision))
        self.encoder = encoder            # landmark crops
        if holistic_encoder is None:
            hw = self.config.holistic_weights
            if hw:
                holistic_encoder = CalcEncoder.from_file(hw, precision=precision)
            elif crops_chosen:
                holistic_encoder = encoder
            else:
                holistic_encoder = CalcEncoder.pretrained("holistic", precision=precision)
        self.holistic_encoder = holistic_encoder   # whole images
        self._bing: BingProposer | None = None
        self._bing_lock = threading.Lock()

    @property
    def whitens_landmarks(self) -> bool:
        """Whether crop descriptors get the crop weights' landmark whitening: ``[crops] whiten``,
        and the weights carry one fitted on crops centred as these are (``[crops] centre``; so
        uncentred crops, which int8 maps need, stay unwhitened)."""
        w = self.encoder.landmark_whitening
        if not self.config.crops.whiten or w is None:
            return False
        fitted = self.encoder.meta.get("landmark_whitening")
        fitted_centred = fitted.get("centre", True) if isinstance(fitted, dict) else True
        return bool(fitted_centred) == self.config.crops.centre

    @property
    def landmark_dim(self) -> int:
        """The length of a crop descriptor as descriptions and maps hold it: the landmark
        whitening's dimensions when it applies (:attr:`whitens_landmarks`), else CALC's 1,064."""
        return int(self.encoder.landmark_whitening.matrix.shape[1]) if self.whitens_landmarks else DESCRIPTOR_DIM

    @property
    def weights_hash(self) -> str:
        """Identifies both encoders: what a stored map's descriptors were made with."""
        a, b = self.encoder.weights_hash, self.holistic_encoder.weights_hash
        return a if self.holistic_encoder is self.encoder else f"{a}+{b}"

    @property
    def encoder_precision(self) -> dict:
        """The precision each encoder computes at, resolved ("bf16" or "fp32"; config "auto" is
        bf16 on CPUs with fast bf16 and fp32 elsewhere): what a map records of its descriptors."""
        return {"crops": getattr(self.encoder, "precision", None),
                "holistic": getattr(self.holistic_encoder, "precision", None)}

    def with_matching(self, **options) -> "PlaceRecognizer":
        """A recogniser that describes exactly as this one does (the same encoders, describing
        options and BING model) and scores with these ``[matching]`` options changed; its
        descriptions and maps are interchangeable with this one's."""
        config = replace(self.config, matching=replace(self.config.matching, **options))
        view = PlaceRecognizer(config, self.encoder, self.holistic_encoder)
        view._bing = self._bing   # a BING model already loaded is reused
        return view

    def bing(self) -> BingProposer | None:
        """The BING model, loaded (and if need be fetched) on first use: a recogniser used only
        for holistic descriptors never needs the model files."""
        pc = self.config.proposals
        if not pc.uses_bing:
            return None
        with self._bing_lock:
            if self._bing is None:
                self._bing = BingProposer(find_bing_dir(pc.bing_dir, pc.allow_download))
        return self._bing

    @property
    def equalize(self) -> Equalize:
        """How crops are equalised: as the crop weights were trained ("encoder"), globally ("on")
        or not at all ("off")."""
        mode = self.config.crops.equalize
        return self.encoder.equalize if mode == "encoder" else mode == "on"

    def equalised(self, gray: np.ndarray) -> np.ndarray:
        """The gray image that crops and the whole image are cut from, equalised as
        :attr:`equalize` says."""
        return equalize_gray(gray, self.equalize)

    def finish_landmarks(self, landmarks: np.ndarray) -> np.ndarray:
        """Crop descriptors as the network gives them -> as a description holds them: centred per
        image (``[crops] centre``), then whitened (:attr:`whitens_landmarks`)."""
        if self.config.crops.centre and len(landmarks):
            landmarks = centre_landmarks(landmarks)
        if self.whitens_landmarks:
            landmarks = whiten_landmarks(landmarks, self.encoder.landmark_whitening)
        return landmarks

    def describe(self, image: np.ndarray | str | os.PathLike) -> ImageDescription:
        """Describe an image array (uint8/uint16 gray, BGR or BGRA) or an image file."""
        name = "image"
        if isinstance(image, (str, bytes, os.PathLike)):
            name = os.fsdecode(image)
            image = load_image(name)
        t0 = time.perf_counter()
        gray = self.equalised(to_gray(image, name))
        h, w = gray.shape
        t1 = time.perf_counter()
        boxes = propose(to_uint8(image, name), self.config.proposals, self.bing())
        t2 = time.perf_counter()
        crops = crop_landmarks(gray, boxes, self.config.crops.aspect)
        t3 = time.perf_counter()
        hol_enc = self.holistic_encoder
        if hol_enc is self.encoder:
            # the whole image rides in the same batch as its landmarks: one forward per image
            desc = self.encoder.encode_prepared(np.concatenate([crops, resize(gray)[None]], axis=0))
            landmarks, whole = desc[:-1], desc[-1:]
        else:
            whole_input = resize(gray) if hol_enc.equalize == self.equalize else hol_enc.prepare(image, name)
            landmarks = self.encoder.encode_prepared(crops)
            whole = hol_enc.encode_prepared(whole_input[None])
        holistic = hol_enc.holistic(whole)[0]
        landmarks = self.finish_landmarks(landmarks)
        t4 = time.perf_counter()
        ms = lambda a, b: round((b - a) * 1000, 2)
        return ImageDescription(boxes=boxes.astype(np.float32), landmarks=landmarks, holistic=holistic,
                                image_size=(w, h),
                                timings_ms={"preprocess": ms(t0, t1), "proposals": ms(t1, t2),
                                            "crops": ms(t2, t3), "encode": ms(t3, t4), "total": ms(t0, t4)})

    def describe_many(self, images, on_error=None) -> list[ImageDescription | None]:
        """Describe a list of arrays or paths; with ``on_error(item, exc)`` a bad file is reported
        and gets None instead of stopping the batch."""
        out = []
        for item in images:
            try:
                out.append(self.describe(item))
            except InvalidImageError as exc:
                if on_error is None:
                    raise
                on_error(item, exc)
                out.append(None)
        return out
