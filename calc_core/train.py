"""Unsupervised CALC training (the paper's Algorithm 1) with the recipes compared in MODEL_CARD.md.

Reference recipe: input one view of a random homography pair, regress the HOG of the other view
through the fc decoder with an L2 (Caffe Euclidean) loss. Options, each a config field so that
every recipe stays selectable: matched histogram equalisation, standardised HOG targets,
photometric noise on the input, random crops/flips, and an added contrastive (InfoNCE) term
between the descriptors of the two views of each pair.
"""
from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from torch.nn import functional as F

from .appearance import NAMES as APPEARANCE_NAMES
from .config import ConfigError, check as check_config, load_toml, to_dict
from .data import load_gray, sample_batch, split_images
from .files import unreadable_reason
from .encoder import CalcEncoder, cpu_has_fast_bf16, pack_weights, save_weights
from .model import INPUT_WIDTH, CalcAutoencoder, data_dependent_init, init_weights
from .preprocess import Equalize
from .synthetic import make_synthetic_set, score_matrix


@dataclass
class TrainConfig:
    data_dir: str = "../shared/data/train_images"
    data_subsets: tuple[str, ...] = ()  # only these top-level folders of data_dir; () = all photos
    out_dir: str = "runs/calc"
    seed: int = 0
    held_out_fraction: float = 0.05   # photos never trained on; the synthetic check uses them
    check_size: int = 200             # places in the synthetic retrieval check
    max_side: int = 320               # photos are kept at most this large in memory
    batch_size: int = 64
    optimizer: Literal["adam", "sgd"] = "adam"
    lr: float = 1e-3
    momentum: float = 0.9             # SGD only
    weight_decay: float = 0.0
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    max_steps: int = 100_000
    max_minutes: float = 60.0         # wall-time budget; training stops at whichever limit comes first
    equalize: bool = True             # histogram equalisation of both views (and at test time)
    # with equalize: CLAHE (8x8 tiles, clip 2) before the global equalisation, in training and in
    # the weights' preprocessing (the weights record equalize "clahe")
    clahe: bool = False
    # whole-image descriptors' power normalisation at test time, stored with the weights (1 = off;
    # training itself is unchanged: it shapes only how the deployed holistic descriptor is compared)
    holistic_power: float = 1.0
    target_norm: Literal["none", "standard"] = "none"
    min_scale: float = 1.0            # random crop area fraction; 1.0 = whole photo
    flip: bool = False
    photometric: float = 0.0          # strength of the random gamma/contrast/brightness on the input
    noise_sigma: float = 0.0          # Gaussian pixel noise on the input (0-1 scale)
    # appearance changes of the input view (calc_core.appearance.NAMES), each with appearance_p
    appearance: tuple[str, ...] = ()
    appearance_p: float = 0.5
    box_crops: float = 0.0            # fraction of views that are proposal-like boxes stretched to 160x120
    contrastive_weight: float = 0.0   # 0 = the paper's objective only
    contrastive_temperature: float = 0.1
    bf16: Literal["auto", "on", "off"] = "auto"
    threads: int = 0                  # torch CPU threads; 0 = torch's default (all cores)
    data_init: bool = False           # centre each conv's pre-activations on real inputs before training
    # real development sets (eval.encoder_check) scored at every evaluation for the log; never
    # trained on. "" = synthetic check only. Read by `python -m calc_core train`, which hands
    # train() the check (calc_core itself never imports eval)
    real_data_root: str = "../shared/data"
    log_every: int = 20
    eval_every: int = 250
    checkpoint_every: int = 250

    @property
    def equalization(self) -> Equalize:
        """What the training views and the saved weights' preprocessing do (calc_core.preprocess)."""
        return "clahe" if self.equalize and self.clahe else self.equalize

    def validate(self) -> None:
        if not 0 < self.held_out_fraction < 1:
            raise ValueError("option 'held_out_fraction' must be in (0, 1)")
        if self.clahe and not self.equalize:
            raise ValueError("option 'clahe' comes before the global equalisation: it needs equalize = true")
        if not 0 < self.min_scale <= 1:
            raise ValueError("option 'min_scale' must be in (0, 1]")
        if not 0 < self.holistic_power <= 1:
            raise ValueError("option 'holistic_power' must be in (0, 1]")
        for name in ("batch_size", "max_steps", "check_size", "max_side", "log_every", "eval_every",
                     "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"option '{name}' must be >= 1")
        unknown = sorted(set(self.appearance) - set(APPEARANCE_NAMES))
        if unknown:
            raise ValueError(f"option 'appearance' has unknown change(s) {', '.join(unknown)}; "
                             f"accepted: {', '.join(APPEARANCE_NAMES)}")
        if not 0 <= self.appearance_p <= 1 or not 0 <= self.box_crops <= 1:
            raise ValueError("options 'appearance_p' and 'box_crops' must be in [0, 1]")
        if self.contrastive_weight > 0 and self.batch_size < 2:
            raise ValueError("option 'contrastive_weight' > 0 needs batch_size >= 2")
        # 0 would stop before the first step (or divide by zero in the schedule); nan/inf would
        # switch the budget off. A file's nan/inf is refused by type, an override's here too.
        if not (self.max_minutes > 0 and math.isfinite(self.max_minutes)):
            raise ValueError(f"option 'max_minutes' must be a finite number > 0, got {self.max_minutes}")
        if not self.contrastive_temperature > 0:   # InfoNCE divides by it: 0 gives a NaN loss
            raise ValueError("option 'contrastive_temperature' must be > 0")
        if not self.lr > 0:
            raise ValueError("option 'lr' must be > 0")
        if not 0 <= self.momentum < 1:
            raise ValueError("option 'momentum' must be in [0, 1)")
        for name in ("weight_decay", "photometric", "noise_sigma", "contrastive_weight", "seed"):
            if getattr(self, name) < 0:   # taken silently (or as "all cores") otherwise
                raise ValueError(f"option '{name}' must be >= 0")
        if self.threads < 0:
            raise ValueError("option 'threads' must be >= 0 (0 = torch's default, all cores)")
        if self.photometric > 2:   # contrast 1 ± 0.5·strength: above 2 it can turn negative, a photo negative
            raise ValueError(f"option 'photometric' must be <= 2 (1 spans gamma 0.4-2.5), got {self.photometric}")
        if self.max_side < INPUT_WIDTH:   # every view is resized to 160x120: smaller photos are only blown up
            raise ValueError(f"option 'max_side' must be >= {INPUT_WIDTH}, the encoder's input width")
        for name in ("data_dir", "out_dir"):   # "" is the current folder: every image under it, or its files
            if not getattr(self, name).strip():
                raise ValueError(f"option '{name}' must name a folder, got an empty string")


def load_config(path: str | Path) -> TrainConfig:
    return load_toml(TrainConfig, path)


class CheckpointError(ValueError):
    """out_dir/checkpoint.pt is not a training checkpoint this code can resume; names the file."""


class TrainingDiverged(ArithmeticError):
    """The loss became NaN or infinite; nothing was saved for that step."""


# What a resume may change: budgets, where the run writes, how often it logs, evaluates and saves,
# and what shapes only the machine (threads, bf16) or the logged evaluations (real_data_root; the
# holistic power, which every evaluation record carries). Every other option defines the run: its
# data and held-out split, objective, augmentations, optimizer and the synthetic check it is judged
# by. Continued under another value, the checkpoint would be recorded with a config it was not
# trained with (and an optimizer's state may not even fit the new one).
RESUMABLE_OPTIONS = frozenset({"max_steps", "max_minutes", "out_dir", "log_every", "eval_every",
                               "checkpoint_every", "threads", "bf16", "real_data_root", "holistic_power"})
# the files of a run in out_dir: a fresh run would overwrite or mix with each
RUN_FILES = ("checkpoint.pt", "train_log.jsonl", "calc_encoder.pt", "summary.json")
CHECKPOINT_KEYS = ("model", "optimizer", "step", "elapsed_s", "rng_state", "config")
MAX_CHECKPOINT_BYTES = 2**30   # a checkpoint is ~80 MB (the net and Adam's two moments)


def prepare_out_dir(out: Path, resume: bool) -> None:
    """Checked before any photo is loaded: ``out`` is a folder that can be written into; a resume
    has a checkpoint there; a fresh run finds no earlier run there to mix with or overwrite."""
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"out_dir {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):   # a real write: os.access says yes to root even on a read-only mount
            pass
    except OSError as exc:
        raise OSError(f"out_dir {out}: cannot write there ({exc.strerror or exc})") from None
    found = [name for name in RUN_FILES if (out / name).exists()]
    # a run stopped before its first checkpoint leaves only its log: nothing can resume it, and a
    # fresh run would overwrite it, so say which file to move aside
    only_a_log = found == ["train_log.jsonl"]
    if resume and not (out / "checkpoint.pt").exists():
        hint = (f"; {out / 'train_log.jsonl'} is the log of a run stopped before its first checkpoint: move it "
                "aside to start afresh" if only_a_log else "")
        raise FileNotFoundError(f"cannot resume: no checkpoint in {out} ({out / 'checkpoint.pt'} not found){hint}")
    if not resume and only_a_log:
        raise FileExistsError(f"out_dir {out} holds the log of a run stopped before its first checkpoint "
                              f"(train_log.jsonl, nothing to resume): move it aside to start afresh, or choose "
                              "another out_dir")
    if not resume and found:
        raise FileExistsError(f"out_dir {out} already holds a run ({', '.join(found)}); pass --resume to "
                              f"continue it or choose another out_dir")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def read_checkpoint(path: Path) -> dict:
    """The training checkpoint at ``path``, loaded to the CPU and checked before any photo is read;
    an empty, truncated, text or weights file under this name is a CheckpointError naming it."""
    problem = unreadable_reason(path, MAX_CHECKPOINT_BYTES)   # a FIFO would block torch.load
    if problem:
        raise CheckpointError(f"{path}: not a training checkpoint ({problem})")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except OSError:
        raise   # cannot be read at all: the OSError names the file
    except Exception as exc:   # a damaged file: EOFError, UnpicklingError, KeyError, RuntimeError ...
        raise CheckpointError(f"{path}: not a training checkpoint ({_first_line(exc)})") from None
    missing = [k for k in CHECKPOINT_KEYS if k not in ck] if isinstance(ck, dict) else list(CHECKPOINT_KEYS)
    if missing:
        raise CheckpointError(f"{path}: not a training checkpoint (no {', '.join(missing)}; a calc_encoder.pt "
                              f"holds only the encoder)")
    try:
        ck["config"] = json.loads(ck["config"])
        ck["rng_state"] = json.loads(ck["rng_state"])
        ck["step"], ck["elapsed_s"] = int(ck["step"]), float(ck["elapsed_s"])
        if not all(isinstance(ck[k], dict) for k in ("config", "model", "optimizer")):
            raise TypeError("config, model or optimizer is not a mapping")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a training checkpoint ({_first_line(exc)})") from None
    expected = {k: v.shape for k, v in CalcAutoencoder().state_dict().items()}
    got = {k: getattr(v, "shape", None) for k, v in ck["model"].items()}
    if got != expected:
        bad = sorted(set(expected) ^ set(got) | {k for k in set(expected) & set(got) if expected[k] != got[k]})
        raise CheckpointError(f"{path}: its model is not a CALC autoencoder (tensors {', '.join(bad[:4])} differ)")
    if ck["config"].get("target_norm") == "standard" and not {"target_mean", "target_std"} <= set(ck):
        raise CheckpointError(f"{path}: target_norm 'standard' but no target statistics")
    return ck


def _same_value(name: str, old, new) -> bool:
    if old == new:
        return True
    # the same photo folder, written relative to the current folder or absolute
    return name == "data_dir" and isinstance(old, str) and Path(old).resolve() == Path(new).resolve()


def check_resumable(stored: dict, cfg: TrainConfig, path: Path) -> None:
    """Refuse to resume the checkpoint at ``path`` (its config ``stored``) under ``cfg`` when an
    option that defines the run differs (RESUMABLE_OPTIONS may change). An option the checkpoint
    does not record was added since: the run had its default."""
    defaults, now = to_dict(TrainConfig()), to_dict(cfg)
    changes = [f"{name} {stored.get(name, defaults[name])!r} -> {new!r}" for name, new in now.items()
               if name not in RESUMABLE_OPTIONS and not _same_value(name, stored.get(name, defaults[name]), new)]
    if changes:
        raise ConfigError(f"cannot resume {path} with other options: {'; '.join(changes)} (a resume may change "
                          f"only {', '.join(sorted(RESUMABLE_OPTIONS))})")


def _record_step(line: bytes) -> int | None:
    """The step a train_log.jsonl line records (a final record: its step count); None if unknown."""
    try:
        rec = json.loads(line)
        return int(rec["final"]["steps"]) if "final" in rec else int(rec["step"])
    except (ValueError, KeyError, TypeError):
        return None


def cut_log(log_path: Path, step: int) -> int:
    """Drop the records of steps after ``step`` (the checkpoint's) from the log, keeping the others
    byte for byte, and return how many were dropped: a killed run logged steps past its last
    checkpoint, which the resumed run logs again. A last line without its newline is a write the
    kill cut short (every record up to a checkpoint was flushed before it was saved): dropped."""
    if not log_path.exists():
        return 0
    def later(line: bytes) -> bool:   # a record of a later step, or a write cut short
        recorded = _record_step(line)
        return not line.endswith(b"\n") or (recorded is not None and recorded > step)

    lines = log_path.read_bytes().splitlines(keepends=True)
    keep = [line for line in lines if not later(line)]
    if len(keep) < len(lines):
        tmp = log_path.with_suffix(".tmp")
        tmp.write_bytes(b"".join(keep))
        tmp.replace(log_path)
    return len(lines) - len(keep)


def check_loss(loss: torch.Tensor, step: int, saved_step: int | None, ckpt_path: Path) -> None:
    """Stop a diverged run before its backward pass and optimizer step, so that no NaN weights
    replace the last good checkpoint (saved checkpoints are not rewritten)."""
    if not torch.isfinite(loss):
        last = (f"the last checkpoint, {ckpt_path}, is of step {saved_step}" if saved_step is not None
                else "no checkpoint was saved")
        raise TrainingDiverged(f"training diverged: the loss is {loss.item()} at step {step}; nothing saved for "
                               f"it, {last}")


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Caffe's EuclideanLoss: half the squared L2 error, summed over dimensions, mean over batch."""
    return 0.5 * (pred - target).pow(2).sum(dim=1).mean()


def info_nce(za: torch.Tensor, zb: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE: view a of pair i should be nearest to view b of pair i in the batch."""
    za, zb = F.normalize(za, dim=1), F.normalize(zb, dim=1)
    logits = za @ zb.T / temperature
    labels = torch.arange(len(za), device=za.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


def target_statistics(images, cfg: TrainConfig, rng: np.random.Generator, n_batches: int = 8):
    targets = np.concatenate([_batch(images, cfg, rng).targets for _ in range(n_batches)])
    return targets.mean(0), targets.std(0) + 1e-3


def standardise_targets(t: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Per-dimension z-score squeezed into the sigmoid's (0, 1) range: 0.5 + z/4, clipped."""
    return np.clip(0.5 + (t - mean) / (4 * std), 0.0, 1.0).astype(np.float32)


def _batch(images, cfg: TrainConfig, rng):
    return sample_batch(images, cfg.batch_size, rng, equalize=cfg.equalization, min_scale=cfg.min_scale,
                        flip=cfg.flip, photometric=cfg.photometric, noise_sigma=cfg.noise_sigma,
                        other_photometric=cfg.photometric if cfg.contrastive_weight > 0 else 0.0,
                        box_crops=cfg.box_crops, appearance=cfg.appearance, appearance_p=cfg.appearance_p)


def _training_encoder(net, cfg: "TrainConfig") -> CalcEncoder:
    """The net being trained as an fp32 encoder, on the device it trains on (CalcEncoder moves its
    net to the device it is given, and switches it to eval mode: callers switch it back)."""
    return CalcEncoder(net, equalize=cfg.equalization, weights_hash="training", precision="fp32",
                       device=next(net.parameters()).device, holistic_power=cfg.holistic_power)


def synthetic_check(net, cfg: "TrainConfig", check) -> dict:
    from .metrics import evaluate_scores  # the project's one implementation of the metrics

    m = evaluate_scores(score_matrix(_training_encoder(net, cfg).encode, check), check.ground_truth)
    net.train()
    return {"recall_at_1": m.recall_at_1, "auc": m.auc}


RealCheck = Callable[[CalcEncoder], dict]   # encoder -> {set: {metric: value}} on real data


def real_check_record(net, cfg: "TrainConfig", real_check: RealCheck) -> dict:
    """The real development sets' metrics of the net being trained (logged only, rounded)."""
    out = real_check(_training_encoder(net, cfg))
    net.train()
    return {k: {m: round(v, 4) for m, v in r.items()} for k, r in out.items()}


def evaluation_record(step: int, net, cfg: "TrainConfig", check, real_check: RealCheck | None) -> dict:
    # the power shapes every holistic figure, so a log resumed under another power says so
    rec = {"step": step, "holistic_power": cfg.holistic_power, "check": synthetic_check(net, cfg, check)}
    if real_check is not None:
        rec["real"] = real_check_record(net, cfg, real_check)
    return rec


def run_fraction(step: int, elapsed_s: float, cfg: TrainConfig) -> float:
    """How much of the run is spent: of its steps or of its time budget, whichever is further
    (the cosine schedule follows it; at 1 the run ends)."""
    return max(step / cfg.max_steps, elapsed_s / (cfg.max_minutes * 60))


def finished_summary(out: Path, step: int, elapsed_s: float, cfg: TrainConfig) -> dict | None:
    """The summary of a run whose checkpoint is its end (step or time budget spent), or None."""
    if run_fraction(step, elapsed_s, cfg) < 1.0:
        return None
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):   # killed before the summary was written: the resume writes it
        return None
    return summary if isinstance(summary, dict) and summary.get("steps") == step else None


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, real_check: RealCheck | None = None) -> dict:
    """Train (or resume) per ``cfg``; ``real_check`` (an encoder's metrics on real data, from
    eval.encoder_check.real_set_check, which ``python -m calc_core train`` builds from
    ``cfg.real_data_root``) is logged at every evaluation. Returns the run's metadata."""
    from tqdm import tqdm

    check_config(cfg, "train config")   # a config built in Python, or changed by replace(), as a file's
    out = Path(cfg.out_dir)
    prepare_out_dir(out, resume)
    ckpt_path = out / "checkpoint.pt"
    log_path = out / "train_log.jsonl"
    ck, dropped = None, 0
    if resume:   # all said before the photos load (minutes for the full set)
        ck = read_checkpoint(ckpt_path)
        check_resumable(ck["config"], cfg, ckpt_path)
        finished = finished_summary(out, ck["step"], ck["elapsed_s"], cfg)
        if finished is not None:   # else the photos load, the checks rerun and the summary loses its loss
            print(f"{out}: the run finished at step {ck['step']} ({ck['elapsed_s'] / 60:.1f} min); nothing to "
                  f"resume (raise max_steps or max_minutes to train on)")
            return finished
        dropped = cut_log(log_path, ck["step"])
    torch.manual_seed(cfg.seed)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    use_bf16 = cfg.bf16 == "on" or (cfg.bf16 == "auto" and (device.type == "cuda" or cpu_has_fast_bf16()))

    train_paths, held_paths = split_images(cfg.data_dir, cfg.held_out_fraction, cfg.data_subsets)
    if not train_paths:
        held = f" ({len(held_paths)} held out by held_out_fraction {cfg.held_out_fraction})" if held_paths else ""
        raise FileNotFoundError(f"no training image files under {cfg.data_dir}{held}")
    images = load_gray(train_paths, cfg.max_side, color="color_gray" in cfg.appearance,
                       label="loading training photos")
    if not images:
        raise FileNotFoundError(f"no readable training images under {cfg.data_dir}: none of the "
                                f"{len(train_paths)} image files tried could be read (first: {train_paths[0]})")
    check = make_synthetic_set(load_gray(held_paths[: cfg.check_size], cfg.max_side, label="loading check photos"))

    model = CalcAutoencoder()
    init_weights(model, cfg.seed)
    if cfg.data_init:
        data_dependent_init(model.encoder, torch.from_numpy(_batch(images, replace(cfg, batch_size=256), rng).inputs))
    # channels_last lets oneDNN pick its fast (bf16/AMX) convolution kernels on CPU: ~20 % per step here
    model = model.to(device, memory_format=torch.channels_last)
    if cfg.optimizer == "adam":
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)

    step, elapsed_before, saved_step = 0, 0.0, None
    stats = target_statistics(images, cfg, rng) if cfg.target_norm == "standard" else None
    if ck is not None:
        try:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
        except (RuntimeError, ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{ckpt_path}: does not fit this model or optimizer ({_first_line(exc)})") from None
        step = saved_step = ck["step"]
        elapsed_before = ck["elapsed_s"]
        rng.bit_generator.state = ck["rng_state"]
        if stats is not None:
            stats = (ck["target_mean"].numpy(), ck["target_std"].numpy())
        print(f"resumed from {ckpt_path} at step {step} ({elapsed_before / 60:.1f} min)"
              + (f"; dropped {dropped} log records of later steps" if dropped else ""))

    def save_checkpoint():
        nonlocal saved_step
        saved_step = step
        blob = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step,
                "elapsed_s": elapsed_before + (time.time() - t0),
                "rng_state": json.dumps(rng.bit_generator.state), "config": json.dumps(to_dict(cfg))}
        if stats is not None:
            blob["target_mean"], blob["target_std"] = torch.from_numpy(stats[0]), torch.from_numpy(stats[1])
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save(blob, tmp)
        tmp.replace(ckpt_path)
        # the encoder so far, usable (and evaluable) while the run goes on or after it is cut off
        partial = {"steps": step, "partial": True, "config": to_dict(cfg)}
        save_weights(pack_weights(model.encoder, cfg.equalization, partial, holistic_power=cfg.holistic_power),
                     out / "calc_encoder.pt")

    t0 = time.time()
    log = log_path.open("a")
    bar = tqdm(total=cfg.max_steps, initial=step, disable=not progress, dynamic_ncols=True)
    last: dict = {}
    model.train()
    if ck is None:  # where training starts from, for the log and the model card
        log.write(json.dumps(evaluation_record(0, model.encoder, cfg, check, real_check)) + "\n")
    while step < cfg.max_steps:
        frac = run_fraction(step, elapsed_before + time.time() - t0, cfg)
        if frac >= 1.0:
            break
        lr = cfg.lr * (0.5 * (1 + math.cos(math.pi * frac)) if cfg.lr_schedule == "cosine" else 1.0)
        for g in opt.param_groups:
            g["lr"] = lr
        b = _batch(images, cfg, rng)
        targets = standardise_targets(b.targets, *stats) if stats is not None else b.targets
        x = torch.from_numpy(b.inputs).to(device).contiguous(memory_format=torch.channels_last)
        y = torch.from_numpy(targets).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_bf16):
            z, pred = model(x)
            rec = reconstruction_loss(pred.float(), y)
            loss = rec
            con = torch.zeros(())
            if cfg.contrastive_weight > 0:
                z_other = model.encoder(torch.from_numpy(b.others).to(device).contiguous(memory_format=torch.channels_last))
                con = info_nce(z.float(), z_other.float(), cfg.contrastive_temperature)
                loss = rec + cfg.contrastive_weight * con
        try:
            check_loss(loss, step + 1, saved_step, ckpt_path)
        except TrainingDiverged:
            bar.close()
            log.close()
            raise
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == 1:
            last = {"step": step, "minutes": round((elapsed_before + time.time() - t0) / 60, 2),
                    "lr": lr, "loss": loss.item(), "reconstruction": rec.item(), "contrastive": con.item()}
            bar.set_postfix(loss=f"{last['loss']:.4f}", rec=f"{last['reconstruction']:.4f}")
            log.write(json.dumps(last) + "\n")
            log.flush()
        if step % cfg.eval_every == 0:
            rec = evaluation_record(step, model.encoder, cfg, check, real_check)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            ev = rec["check"]
            real = "".join(f"; {k} {v['recall_at_1']:.2f}" for k, v in rec.get("real", {}).items())
            bar.write(f"step {step}: synthetic check recall@1 {ev['recall_at_1']:.3f} AUC {ev['auc']:.3f}{real}")
        if step % cfg.checkpoint_every == 0:
            save_checkpoint()
    bar.close()
    save_checkpoint()
    total_s = elapsed_before + time.time() - t0
    final = synthetic_check(model.encoder, cfg, check)
    meta = {"steps": step, "wall_minutes": round(total_s / 60, 1), "batch_size": cfg.batch_size,
            "final_loss": last.get("loss"), "final_reconstruction": last.get("reconstruction"),
            "synthetic_check": final,
            "real_check": real_check_record(model.encoder, cfg, real_check) if real_check else None, "device": str(device), "bf16": use_bf16,
            "n_train_images": len(images), "n_check": len(check.queries), "config": to_dict(cfg)}
    # through a temporary file, as the partial ones: a cut-off final write keeps the last checkpoint's weights
    save_weights(pack_weights(model.encoder, cfg.equalization, meta, holistic_power=cfg.holistic_power), out / "calc_encoder.pt")
    (out / "summary.json").write_text(json.dumps(meta, indent=2))
    log.write(json.dumps({"final": meta}) + "\n")
    log.close()
    print(f"done: {step} steps in {total_s / 60:.1f} min; synthetic check {final}; weights {out / 'calc_encoder.pt'}")
    return meta
