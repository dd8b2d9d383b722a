"""Inference API: ``CalcEncoder.pretrained().encode(images) -> (N, 1064) float32, L2-normalised``."""
from __future__ import annotations

import hashlib
import io
import os
from functools import lru_cache
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch
from torch.nn import functional as F

from .files import unreadable_reason
from .model import DESCRIPTOR_DIM, INPUT_HEIGHT, INPUT_WIDTH, CalcEncoder3, init_weights
from .preprocess import Equalize, check_equalize, prepare, to_tensor_batch
from .whitening import Whitening

# two shipped files (calc_core/MODEL_CARD.md): one network describes landmark crops, a longer-trained
# one whole images (better holistic, worse on crops); a single-file user passes either to from_file
BUNDLED_WEIGHTS = Path(__file__).with_name("weights") / "calc_encoder.pt"
BUNDLED_HOLISTIC_WEIGHTS = Path(__file__).with_name("weights") / "calc_holistic.pt"
WEIGHTS_FORMAT = "calc-encoder"
WEIGHTS_VERSION = 1

Precision = Literal["auto", "fp32", "bf16"]

# Crops per forward pass on the CPU. A larger pass makes activations over 32 MB (conv1's output
# is 0.65 MB per crop in bf16), which glibc maps fresh from the kernel on every call and frees
# back: the page faults cost more than the convolutions (batch 51 in one pass was ~30 % slower
# than in passes of 16 here). Under that size freed buffers are reused.
CPU_PASS = 16


MAX_WEIGHTS_BYTES = 64 * 2**20   # the shipped file is 0.55 MB


class WeightsError(ValueError):
    """A weights file is missing, not CALC encoder weights, or has wrong tensor shapes."""


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True where the CPU has native bf16 matmul (AMX or AVX512-BF16); elsewhere bf16 is emulated."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def _resolve_precision(precision: Precision, device: torch.device) -> str:
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_fast_bf16() else "fp32"


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """L2 normalisation that leaves all-zero rows at zero instead of NaN."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(norm, np.float32(1e-12))


def check_holistic_power(power, what: str) -> float:
    """A power-normalisation exponent: a finite number in (0, 1] (1 = off)."""
    if isinstance(power, bool) or not isinstance(power, (int, float)) or not 0 < power <= 1:
        raise WeightsError(f"{what} must be a number in (0, 1], got {power!r}")
    return float(power)


def power_normalize(descriptors: np.ndarray, power: float) -> np.ndarray:
    """Rows raised element-wise to ``power`` (sign kept), then L2-normalised again.

    Power normalisation (Perronnin et al., ECCV 2010; Jégou et al. for VLAD) damps the few large
    activations that dominate a cosine. A whole image's CALC descriptor is bursty under condition
    change — lighting or season moves a few strong responses — and the square root made it the
    better holistic cue on four of the five real sets (calc_core/MODEL_CARD.md)."""
    if power == 1.0:
        return descriptors
    return l2_normalize(np.sign(descriptors) * np.abs(descriptors) ** np.float32(power))


class CalcEncoder:
    """The deployed CALC encoder plus its preprocessing.

    ``equalize`` (histogram equalisation before resizing: False, True or "clahe", see
    :data:`calc_core.preprocess.Equalize`) is stored with the weights, so an encoder always
    preprocesses the way it was trained; so are the whole-image descriptor's
    ``holistic_power`` and optional whitening (see :meth:`holistic`), and the optional
    ``landmark_whitening`` that the landmark pipeline applies to its centred crop descriptors.
    """

    def __init__(self, net: CalcEncoder3, *, equalize: Equalize, weights_hash: str,
                 precision: Precision = "auto", device: str | torch.device | None = None,
                 meta: dict | None = None, whitening: "Whitening | None" = None, holistic_power: float = 1.0,
                 landmark_whitening: "Whitening | None" = None):
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.whitening = whitening
        self.landmark_whitening = landmark_whitening
        self.holistic_power = check_holistic_power(holistic_power, "holistic_power")
        self.net = net.to(self.device).eval()
        self.equalize = check_equalize(equalize)
        self.weights_hash = weights_hash
        self.precision = _resolve_precision(precision, self.device)
        self.meta = dict(meta or {})
        if self.device.type == "cpu":
            self.net = self.net.to(memory_format=torch.channels_last)

    # -- constructors ---------------------------------------------------------------------------
    @classmethod
    def untrained(cls, seed: int = 0, equalize: Equalize = True, **kw) -> "CalcEncoder":
        """Randomly initialised encoder: the baseline every trained model must beat."""
        net = CalcEncoder3()
        init_weights(net, seed)
        return cls(net, equalize=equalize, weights_hash=f"untrained-seed{seed}", **kw)

    @classmethod
    def from_file(cls, path: str | Path, **kw) -> "CalcEncoder":
        path = Path(path)
        try:
            problem = unreadable_reason(path, MAX_WEIGHTS_BYTES)
            if problem:
                raise WeightsError(f"CALC weights {path}: {problem}")
            raw = path.read_bytes()
        except OSError as exc:
            # a relative path (from a config file, say) is read from the working directory: show where
            where = "" if path.is_absolute() else f" (looked for {Path.cwd() / path})"
            raise WeightsError(f"cannot read CALC weights {path}: {exc.strerror or exc}{where}") from None
        try:
            blob = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for corrupt/unsafe files
            # torch's own message runs to many lines and suggests turning the safe loader off: say ours
            raise WeightsError(f"{path}: not a readable CALC weights file (corrupt, not a torch file, or it holds "
                               f"objects other than tensors; {type(exc).__name__})") from None
        state, equalize, meta = _unpack(blob, path)
        whitening = _unpack_whitening(blob, path, "whitening")
        landmark_whitening = _unpack_whitening(blob, path, "landmark_whitening")
        power = _unpack_holistic_power(blob, path)
        net = CalcEncoder3()
        net.load_state_dict(state)
        digest = hashlib.sha256(raw).hexdigest()[:16]
        return cls(net, equalize=equalize, weights_hash=digest, meta=meta, whitening=whitening,
                   holistic_power=power, landmark_whitening=landmark_whitening, **kw)

    @classmethod
    def pretrained(cls, kind: Literal["crops", "holistic"] = "crops", **kw) -> "CalcEncoder":
        """An encoder trained here and shipped in the package (see calc_core/MODEL_CARD.md):
        ``kind="crops"`` for landmark crops, ``"holistic"`` for whole images."""
        paths = {"crops": BUNDLED_WEIGHTS, "holistic": BUNDLED_HOLISTIC_WEIGHTS}
        if kind not in paths:
            raise ValueError(f"kind must be 'crops' or 'holistic', got {kind!r}")
        path = paths[kind]
        if not path.exists():
            raise WeightsError(f"bundled CALC weights missing: {path}; reinstall the package")
        return cls.from_file(path, **kw)

    # -- inference -------------------------------------------------------------------------------
    def prepare(self, image: np.ndarray, name: str = "image") -> np.ndarray:
        """Any image -> the 120x160 uint8 network input (gray, optional equalisation, resize)."""
        return prepare(image, self.equalize, name)

    def encode(self, images: Sequence[np.ndarray] | np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Holistic descriptors of whole images: (N, 1064) float32, L2-normalised, never NaN
        (whitened when the weights carry a whitening, see :meth:`holistic`)."""
        if isinstance(images, np.ndarray) and images.ndim in (2, 3) and images.dtype != object:
            if images.ndim == 2 or images.shape[-1] in (1, 3, 4):
                images = [images]
        prepared = [self.prepare(img, f"image {i}") for i, img in enumerate(images)]
        return self.holistic(self.encode_prepared(
            np.asarray(prepared, dtype=np.uint8).reshape(-1, INPUT_HEIGHT, INPUT_WIDTH), batch_size))

    def holistic(self, descriptors: np.ndarray) -> np.ndarray:
        """Whole-image descriptors from :meth:`encode_prepared` rows: power-normalised (each value
        raised to ``holistic_power``, then L2 again), then whitened when the weights carry a
        whitening. Landmark crops get neither."""
        powered = power_normalize(descriptors, self.holistic_power)
        return powered if self.whitening is None else self.whitening.apply(powered)

    @torch.inference_mode()
    def encode_prepared(self, batch: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """Descriptors of already prepared (N, 120, 160) uint8 inputs, one forward per
        ``batch_size`` inputs (at most CPU_PASS on the CPU); L2-normalised, neither powered nor whitened
        (what landmark crops get; whole images go on through :meth:`holistic`)."""
        n = len(batch)
        if self.device.type == "cpu" and batch_size > CPU_PASS and n:
            passes = -(-n // CPU_PASS)
            batch_size = max(1, -(-n // passes))   # equal passes: 51 crops -> 13+13+13+12, no 3-crop tail
        out = np.empty((n, DESCRIPTOR_DIM), dtype=np.float32)
        for start in range(0, n, batch_size):
            x = torch.from_numpy(to_tensor_batch(batch[start:start + batch_size])).to(self.device)
            out[start:start + len(x)] = self.forward_raw(x).float().cpu().numpy()
        return l2_normalize(out)

    def forward_raw(self, x: torch.Tensor) -> torch.Tensor:
        """Unnormalised descriptors of a (N, 1, 120, 160) float tensor, at this encoder's precision."""
        if self.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        if self.precision == "bf16":
            with torch.autocast(self.device.type, dtype=torch.bfloat16):
                return self.net(x)
        return self.net(x)


def pack_weights(net: CalcEncoder3, equalize: Equalize, meta: dict, whitening: "Whitening | None" = None,
                 holistic_power: float = 1.0, landmark_whitening: "Whitening | None" = None) -> dict:
    """The deploy-only weights blob: encoder tensors plus the preprocessing flag and provenance,
    and optionally the holistic power, the holistic whitening and the landmark whitening
    (optional keys: files without them load as power 1, no whitening)."""
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    blob = {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION, "equalize": check_equalize(equalize),
            "meta": meta, "state_dict": state}
    if check_holistic_power(holistic_power, "holistic_power") != 1.0:
        blob["holistic_power"] = float(holistic_power)
    for key, w in (("whitening", whitening), ("landmark_whitening", landmark_whitening)):
        if w is not None:
            blob[key] = {"mean": torch.from_numpy(w.mean.copy()), "matrix": torch.from_numpy(w.matrix.copy())}
    return blob


def check_weights_out(out: str | Path) -> Path:
    """``out`` as a Path, or a WeightsError naming it when it is a folder or its folder is missing
    (checked before long work, such as fitting a whitening, not after it)."""
    out = Path(out)
    if out.is_dir():
        raise WeightsError(f"cannot write weights to {out}: it is a folder")
    if not out.parent.is_dir():
        problem = "is a file, not a folder" if out.parent.exists() else "does not exist"
        raise WeightsError(f"cannot write weights to {out}: {out.parent} {problem}")
    if out.is_file() and out.stat().st_size and not _is_torch_file(out):   # a photo, a map, a config: not ours
        raise WeightsError(f"cannot write weights to {out}: it exists and is not a weights file, so it is left "
                           f"as it is; name a new file or remove that one first")
    return out


def _is_torch_file(path: Path) -> bool:
    """Whether ``path`` is a file torch.save wrote (a zip archive holding data.pkl), as every
    weights file this code writes is."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return any(name == "data.pkl" or name.endswith("/data.pkl") for name in z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def save_weights(blob: dict, out: str | Path) -> None:
    """Write a weights blob to ``out`` through a temporary file beside it, so an interrupted write
    (or ``out`` naming the source file) never leaves a half-written weights file."""
    out = check_weights_out(out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        torch.save(blob, tmp)
        os.replace(tmp, out)
    except (OSError, RuntimeError) as exc:   # torch reports a failed write as RuntimeError
        tmp.unlink(missing_ok=True)
        raise WeightsError(f"cannot write weights to {out}: {exc}") from None


def with_holistic_power(weights: str | Path, out: str | Path, power: float) -> CalcEncoder:
    """Write ``weights`` to ``out`` with another holistic power normalisation (everything else
    kept, the source recorded in the meta); returns the encoder of the new file."""
    enc = CalcEncoder.from_file(weights)
    if enc.whitening is not None and power != enc.holistic_power:   # a whitening is fitted to one power
        raise WeightsError(f"{weights} carries a whitening fitted at holistic power {enc.holistic_power}; "
                           f"set the power on the unwhitened weights, then run `python -m calc_core whiten`")
    meta = {**enc.meta, "holistic_power_from": enc.weights_hash}
    save_weights(pack_weights(enc.net, enc.equalize, meta, enc.whitening, check_holistic_power(power, "power"),
                              enc.landmark_whitening), out)
    return CalcEncoder.from_file(out)


def _unpack_holistic_power(blob: dict, path: Path) -> float:
    try:
        return check_holistic_power(blob.get("holistic_power", 1.0), "'holistic_power'")
    except WeightsError as exc:
        raise WeightsError(f"{path}: {exc}") from None


def _unpack_whitening(blob: dict, path: Path, key: str) -> "Whitening | None":
    w = blob.get(key)
    if w is None:
        return None
    if not isinstance(w, dict) or not all(isinstance(w.get(k), torch.Tensor) for k in ("mean", "matrix")):
        raise WeightsError(f"{path}: '{key}' must hold the tensors 'mean' and 'matrix'")
    mean, matrix = w["mean"].float().numpy(), w["matrix"].float().numpy()
    # the holistic whitening keeps the descriptor's length; the landmark one may project to fewer dims
    fewest = DESCRIPTOR_DIM if key == "whitening" else 1
    dims_ok = matrix.ndim == 2 and matrix.shape[0] == DESCRIPTOR_DIM and fewest <= matrix.shape[1] <= DESCRIPTOR_DIM
    if mean.shape != (DESCRIPTOR_DIM,) or not dims_ok:
        expected = f"{DESCRIPTOR_DIM}" if key == "whitening" else f"d <= {DESCRIPTOR_DIM}"
        raise WeightsError(f"{path}: {key} shapes {tuple(mean.shape)} and {tuple(matrix.shape)}, "
                           f"expected ({DESCRIPTOR_DIM},) and ({DESCRIPTOR_DIM}, {expected})")
    if not (np.isfinite(mean).all() and np.isfinite(matrix).all()):
        raise WeightsError(f"{path}: {key} holds NaN or infinity")
    return Whitening(mean, matrix)


def _unpack(blob, path: Path):
    if not isinstance(blob, dict) or blob.get("format") != WEIGHTS_FORMAT:
        raise WeightsError(f"{path}: not a CALC encoder weights file (missing format tag '{WEIGHTS_FORMAT}')")
    if blob.get("version") != WEIGHTS_VERSION:
        raise WeightsError(f"{path}: weights format version {blob.get('version')!r}, this code reads {WEIGHTS_VERSION}")
    state = blob.get("state_dict")
    expected = {k: tuple(v.shape) for k, v in CalcEncoder3().state_dict().items()}
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: no state_dict")
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    if missing or extra:
        raise WeightsError(f"{path}: tensor names differ from the CALC encoder (missing {missing}, unexpected {extra})")
    for k, shape in expected.items():
        if not isinstance(state[k], torch.Tensor):
            raise WeightsError(f"{path}: '{k}' is a {type(state[k]).__name__}, not a tensor")
        got = tuple(state[k].shape)
        if got != shape:
            raise WeightsError(f"{path}: tensor '{k}' has shape {got}, the CALC encoder needs {shape}")
        if not torch.is_floating_point(state[k]) or not torch.isfinite(state[k]).all():
            raise WeightsError(f"{path}: tensor '{k}' holds NaN, infinity or non-float values")
    equalize, meta = blob.get("equalize", True), blob.get("meta", {})
    if not (isinstance(equalize, bool) or equalize == "clahe") or not isinstance(meta, dict):
        raise WeightsError(f"{path}: 'equalize' must be true, false or 'clahe' and 'meta' a table "
                           f"(got {type(equalize).__name__} and {type(meta).__name__})")
    return state, equalize, dict(meta)
