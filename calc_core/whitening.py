"""Whitening of holistic descriptors, learned on training photos (never on evaluation images).

CALC's descriptors are ReLU outputs: every image shares a large common component and a few
directions carry most of the variance, so cosine similarity is dominated by what all images have
in common (and, across a condition change, by the condition). Whitening — subtract the mean
descriptor, rescale the principal directions to unit variance — is the standard remedy for
global descriptors (Jégou & Chum, ECCV 2012; NetVLAD ships PCA-whitening). It is learned once on
generic photos and stored with the weights; here it is a full-rank ZCA, so the descriptor keeps
its 1,064 dimensions, with a regularising ``eps`` added to every eigenvalue (a fraction of the
mean eigenvalue) so that directions of almost no variance are not blown up.

The holistic whitening (``whitening`` in a weights file) applies to whole-image descriptors.
Landmark crops have their own (``landmark_whitening``), fitted by ``python -m landmarks
whiten-crops`` on the centred crop descriptors of BING boxes of training photos, and kept to the
leading ``dims`` principal directions (a D x dims projection): the rest carry little but noise
under condition change (measured in MODEL_CARD.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Whitening:
    mean: np.ndarray     # (D,) float32
    matrix: np.ndarray   # (D, D) float32, symmetric (full rank); or (D, d): a projection to d dims

    def apply(self, descriptors: np.ndarray) -> np.ndarray:
        """L2-normalised ``(x - mean) @ matrix`` of each row, as float32 (an all-zero result stays
        zero). Computed in float64, so that the float32 result practically never depends on how
        the product is split over threads (a map built by parallel workers holds the same bytes as
        one built in one process; tested); and by torch, whose threads are the encoder's: after a
        numpy (OpenBLAS) product its idle threads keep spinning and slowed the next CALC forward
        by ~60 ms."""
        x = torch.from_numpy(np.ascontiguousarray(np.asarray(descriptors, np.float64) - self.mean)) @ torch.from_numpy(
            np.ascontiguousarray(self.matrix, np.float64))
        x = x.numpy()
        return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def regularised_inverse_sqrt(eigenvalues: np.ndarray, eps: float) -> np.ndarray:
    """(lambda + eps * mean(lambda))^-1/2 of non-negative eigenvalues: both fits' regulariser, so
    that directions of almost no variance are not blown up."""
    return (eigenvalues + eps * max(eigenvalues.mean(), 1e-12)) ** -0.5


def fit_whitening(descriptors: np.ndarray, eps: float = 0.01, dims: int | None = None) -> Whitening:
    """ZCA whitening of the rows of ``descriptors`` (N, D), N > 1: mean, then
    V diag((lambda + eps * mean(lambda))^-1/2) V^T from the covariance's eigendecomposition.

    ``dims``: PCA-whitening to the leading ``dims`` principal directions instead: the matrix is
    the (D, dims) projection V diag(...) with V and lambda cut to them (and the mean taken over
    the kept eigenvalues), so whitened descriptors have ``dims`` entries."""
    x = np.asarray(descriptors, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise ValueError(f"fit_whitening needs (N, D) descriptors with N >= 2, got shape {x.shape}")
    if not (eps > 0 and math.isfinite(eps)):   # nan writes a NaN matrix, inf an all-zero one
        raise ValueError(f"eps must be a finite number > 0, got {eps}")
    if dims is not None and not 1 <= dims <= x.shape[1]:
        raise ValueError(f"dims must be in [1, {x.shape[1]}], got {dims}")
    mean = x.mean(axis=0)
    lam, vec = np.linalg.eigh(np.cov((x - mean).T))      # ascending eigenvalues
    lam, vec = np.maximum(lam[::-1], 0.0), vec[:, ::-1]
    if dims is not None:
        lam, vec = lam[:dims], vec[:, :dims]
    scale = regularised_inverse_sqrt(lam, eps)
    matrix = vec * scale if dims is not None else (vec * scale) @ vec.T
    return Whitening(mean.astype(np.float32), matrix.astype(np.float32))


def fit_learned_whitening(descriptors: np.ndarray, pairs_a: np.ndarray, pairs_b: np.ndarray, dims: int,
                          eps: float = 1.0) -> Whitening:
    """Whitening learned from matching pairs (Radenović et al., TPAMI 2018): rows ``pairs_a[k]``
    and ``pairs_b[k]`` describe the same thing under two conditions. Subtract the mean of
    ``descriptors``, whiten by the covariance of the pairs' differences, C_S^-1/2 (``eps`` x its
    mean eigenvalue added to each eigenvalue), then rotate to the principal directions of the
    result and keep the leading ``dims``: directions along which a condition change moves a
    descriptor are shrunk, those that tell things apart kept. Returns the (D, dims) projection."""
    x = np.asarray(descriptors, np.float64)
    a, b = np.asarray(pairs_a, np.float64), np.asarray(pairs_b, np.float64)
    if x.ndim != 2 or len(x) < 2 or a.shape != b.shape or a.ndim != 2 or len(a) < 2 or a.shape[1] != x.shape[1]:
        raise ValueError(f"fit_learned_whitening needs (N, D) descriptors and two equal (M, D) pair arrays, "
                         f"N, M >= 2; got {x.shape}, {a.shape} and {b.shape}")
    if not (eps > 0 and math.isfinite(eps)):
        raise ValueError(f"eps must be a finite number > 0, got {eps}")
    if not 1 <= dims <= x.shape[1]:
        raise ValueError(f"dims must be in [1, {x.shape[1]}], got {dims}")
    mean = x.mean(axis=0)
    diff = a - b
    lam, vec = np.linalg.eigh(diff.T @ diff / len(diff))
    lam = np.maximum(lam, 0.0)
    inv_sqrt = vec * regularised_inverse_sqrt(lam, eps)                  # columns span C_S^-1/2
    _, rot = np.linalg.eigh(np.cov(((x - mean) @ inv_sqrt).T))
    matrix = inv_sqrt @ rot[:, ::-1][:, :dims]
    return Whitening(mean.astype(np.float32), matrix.astype(np.float32))


def whiten_weights(weights: str, out: str, data_dir: str, held_out_fraction: float = 0.05,
                   n_photos: int = 2000, eps: float = 0.01, max_side: int = 320, seed: int = 0,
                   data_subsets: tuple[str, ...] = ()) -> Whitening:
    """Fit the holistic whitening of ``weights`` on ``n_photos`` training photos (the training
    split of ``data_dir``, limited to ``data_subsets`` as the training config limits it:
    held-back photos and evaluation images are never used) and write the weights with it to ``out``."""
    from .data import load_gray, split_images
    from .encoder import CalcEncoder, check_weights_out, pack_weights, power_normalize, save_weights

    check_weights_out(out)
    enc = CalcEncoder.from_file(weights, precision="fp32")
    train, _ = split_images(data_dir, held_out_fraction, data_subsets)
    if len(train) < 2:
        raise FileNotFoundError(f"whitening needs training photos; found {len(train)} under {data_dir}")
    pick = np.random.default_rng(seed).choice(len(train), min(n_photos, len(train)), replace=False)
    photos = load_gray([train[i] for i in sorted(pick)], max_side, label="loading whitening photos")
    if len(photos) < 2:
        raise FileNotFoundError(f"whitening needs at least 2 readable training photos; {len(photos)} of the "
                                f"{len(pick)} tried under {data_dir} could be read")
    raw = enc.encode_prepared(np.stack([enc.prepare(p) for p in photos]))
    whitening = fit_whitening(power_normalize(raw, enc.holistic_power), eps)   # whitening follows the power
    meta = {**enc.meta, "whitening": {"photos": len(photos), "eps": eps, "data_dir": str(data_dir),
                                      "held_out_fraction": held_out_fraction, "seed": seed,
                                      **({"data_subsets": list(data_subsets)} if data_subsets else {}),
                                      "from_weights": enc.weights_hash}}
    save_weights(pack_weights(enc.net, enc.equalize, meta, whitening, enc.holistic_power, enc.landmark_whitening), out)
    return whitening
