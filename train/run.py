"""The run loop both training stages share: checkpoints and exact resume, log.jsonl, snapshots, a
progress bar and skipping of non-finite steps. A stage is a small *system* that builds its model and
returns one step's losses as a dict; ``RunLoop`` does everything else.

A system (duck-typed, see ``Stage1Trainer`` and ``Stage2System``) has:
    name              "stage 1", "stage 2": the progress bar's label and the checkpoint's tag
    total_steps       the step count of a complete run
    optim             its torch optimiser (the loop zeroes, checks and steps it)
    parameters()      the trained tensors (their gradients are checked for NaN/inf)
    losses(step)      {"loss": scalar tensor, ...}: logged keys; keys starting with "_" are kept for
                      the snapshot only
    state_dict() / load_state_dict(d)
                      everything but the loop's counters: model, optimiser, RNG states as tensors
                      (``dwg.train.checkpoint.numpy_rng_state`` for numpy generators), so weights_only loads it
    snapshot(record)  an (H, W, 3) uint8 image of the last step, or None
    finish(out_dir)   writes the stage's product at the end (field.pt, avatar.pt)
    before_step(step) optional: work done before the gradient step (occupancy updates, schedules)

Run directory (file names prefixed by the stage's ``tag``, "" for Stage I, "stage2_" for Stage II):
config.yaml (the resolved config), checkpoints/last.pt (every checkpoint_every steps and at the end,
atomic rename), snapshots/step_XXXXXX.png, log.jsonl (one JSON object per logged step).
Resuming restores everything the next step depends on, so step k of a resumed run reproduces step k
of an uninterrupted one; log lines written after the checkpoint are dropped (those steps run again).
``max_consecutive_bad_steps`` non-finite steps in a row stop the run with TrainingDiverged.

Checkpoints are read by ``load_checkpoint`` only, through ``dwg.train.checkpoint.safe_torch_load``
(weights-only), so a crafted file cannot run code; anything else fails with one line naming the file and the fix.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dwg.train.checkpoint import CheckpointError, safe_torch_load
from dwg.usd import DwgError, atomic_output

CHECKPOINT_FORMAT = "dwg.train.checkpoint"
CHECKPOINT_VERSION = 1


class TrainingDiverged(RuntimeError):
    """Too many consecutive steps produced a NaN/inf loss or gradient."""


@dataclass
class LoopConfig:
    """How often the loop writes (0 disables), and when it gives up on non-finite steps. Each stage's
    config holds one as ``loop``; the flat keys (``--set log_every=1``, ``stage2.checkpoint_every=6``)
    still set it (``dwg.train.config.apply_overrides`` maps them)."""

    checkpoint_every: int = 1000  # steps between checkpoints (checkpoints/last.pt, stage2_last.pt; 0: only at the end)
    snapshot_every: int = 500  # steps between snapshots/*.png
    log_every: int = 10  # steps between log records (log.jsonl, stage2_log.jsonl)
    max_consecutive_bad_steps: int = 20  # non-finite steps in a row that stop the run


def load_checkpoint(path, stage: str | None = None, device="cpu") -> dict:
    """A checkpoint written by ``RunLoop`` (``safe_torch_load``: weights only, never runs code).
    ``stage``: refuse a checkpoint of another stage. Raises CheckpointError."""
    p = Path(path)
    fix = "delete it and start the run again without --resume"
    if not p.exists():
        raise CheckpointError.at(p, "checkpoint", "no such file", "drop --resume to start a new run")
    ck = safe_torch_load(p, map_location=device, fix=fix)
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError.at(p, "checkpoint", "not a dwg-train checkpoint (no dwg format tag)", fix)
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError.at(p, "checkpoint", f"version {ck.get('version')!r}, this dwg reads "
                                 f"{CHECKPOINT_VERSION}", fix)
    if stage is not None and ck.get("stage") != stage:
        raise CheckpointError.at(p, "checkpoint", f"written by {ck.get('stage')!r}, not {stage!r}",
                                 "resume it with the stage that wrote it")
    for key in ("step", "bad_steps", "consecutive_bad", "system", "torch_rng"):
        if key not in ck:
            raise CheckpointError.at(p, f"checkpoint {key}", "missing from the checkpoint (truncated file?)", fix)
    return ck


def write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    with atomic_output(path, field="snapshot", suffix=".png") as tmp:
        if not cv2.imwrite(tmp, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise DwgError.at(path, "snapshot", "OpenCV could not write the PNG", "check free space and permissions")


def save_torch(path: Path, payload: dict, field: str, error=DwgError) -> Path:
    """torch.save through a temporary name beside ``path`` and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, field=field, suffix=".tmp", error=error) as tmp:
        torch.save(payload, tmp)
    return path


class RunLoop:
    """Drives one system in one run directory (see the module docstring)."""

    def __init__(self, system, out_dir, config: dict, settings: LoopConfig, progress: bool = True,
                 save_config=None, tag: str = ""):
        self.system = system
        self.out = Path(out_dir)
        self.config = config
        self.settings = settings
        self.progress = progress
        self._save_config = save_config
        self.tag = tag  # file-name prefix, so two stages share one run directory
        self.step = 0
        self.bad_steps = 0
        self.consecutive_bad = 0
        self.last: dict = {}

    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoints" / f"{self.tag}last.pt"

    @property
    def log_path(self) -> Path:
        return self.out / f"{self.tag}log.jsonl"

    def save_checkpoint(self) -> None:
        payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "stage": self.system.name,
                   "step": self.step, "bad_steps": self.bad_steps, "consecutive_bad": self.consecutive_bad,
                   "system": self.system.state_dict(), "torch_rng": torch.random.get_rng_state(),
                   "config": self.config}
        save_torch(self.checkpoint_path, payload, "checkpoint", CheckpointError)

    def load_checkpoint(self, path=None) -> None:
        ck = load_checkpoint(path or self.checkpoint_path, self.system.name)
        try:
            self.system.load_state_dict(ck["system"])
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as exc:
            raise CheckpointError.at(path or self.checkpoint_path, "checkpoint system",
                                     f"does not fit this run's model ({str(exc).splitlines()[0][:120]})",
                                     "resume with the run's own config.yaml, or start a new run") from None
        torch.random.set_rng_state(ck["torch_rng"].cpu())
        self.step, self.bad_steps, self.consecutive_bad = int(ck["step"]), int(ck["bad_steps"]), int(ck["consecutive_bad"])

    def train_step(self) -> dict:
        """One optimisation step at self.step; returns the logged record."""
        sysm = self.system
        step = self.step
        if hasattr(sysm, "before_step"):
            sysm.before_step(step)
        sysm.optim.zero_grad(set_to_none=True)
        out = sysm.losses(step)
        loss = out["loss"]
        ok = bool(torch.isfinite(loss))
        if ok:
            loss.backward()
            ok = all(bool(torch.isfinite(p.grad).all()) for p in sysm.parameters() if p.grad is not None)
        if ok:
            sysm.optim.step()
            self.consecutive_bad = 0
        else:
            sysm.optim.zero_grad(set_to_none=True)
            self.bad_steps += 1
            self.consecutive_bad += 1
        record = {"step": step, "loss": float(loss.detach()), "skipped": not ok,
                  **{k: v for k, v in out.items() if k != "loss" and not k.startswith("_")}}
        self.last = out
        self.step += 1
        if self.consecutive_bad >= self.settings.max_consecutive_bad_steps:
            self.save_checkpoint()
            raise TrainingDiverged(
                f"{sysm.name} stopped at step {step}: {self.consecutive_bad} consecutive steps had a NaN/inf loss "
                f"or gradient ({self.bad_steps} in all); lower the learning rates or check the guidance models; "
                f"the last good state is in {self.checkpoint_path}")
        return record

    def _drop_log_after_checkpoint(self):
        path = self.log_path
        if not path.exists():
            return
        with open(path, encoding="utf-8") as f:
            kept = [line for line in f if line.strip() and json.loads(line)["step"] < self.step]
        with atomic_output(path, field="log", suffix=".tmp") as tmp:
            Path(tmp).write_text("".join(kept), encoding="utf-8")

    def snapshot(self, record: dict) -> None:
        img = self.system.snapshot(record, self.last)
        if img is not None:
            write_png(self.out / "snapshots" / f"{self.tag}step_{record['step']:06d}.png", img)

    def run(self, resume: bool = False, stop_at: int | None = None) -> dict:
        """Train until the system's end (or step ``stop_at``); returns a summary."""
        s, total = self.settings, self.system.total_steps
        if resume:
            self.load_checkpoint()
            self._drop_log_after_checkpoint()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "snapshots").mkdir(exist_ok=True)
        if self._save_config is not None:
            self._save_config(self.out)
        end = total if stop_at is None else min(stop_at, total)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=self.step, desc=self.system.name, unit="step", dynamic_ncols=True)
        t0, first = time.perf_counter(), self.step
        with open(self.log_path, "a", encoding="utf-8") as log:
            while self.step < end:
                record = self.train_step()
                i = record["step"]
                if (s.log_every and i % s.log_every == 0) or self.step == end:
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                if s.snapshot_every and (i % s.snapshot_every == 0 or self.step == total):
                    self.snapshot(record)
                if s.checkpoint_every and self.step % s.checkpoint_every == 0:
                    self.save_checkpoint()
                if bar is not None:
                    bar.set_postfix(loss=f"{record['loss']:.4g}", phase=record.get("phase", ""))
                    bar.update(1)
        if bar is not None:
            bar.close()
        self.save_checkpoint()
        if self.step >= total:
            self.system.finish(self.out)
        dt = time.perf_counter() - t0
        return {"step": self.step, "bad_steps": self.bad_steps, "seconds": dt,
                "steps_per_second": (self.step - first) / dt if dt > 0 else 0.0, "out": str(self.out)}
