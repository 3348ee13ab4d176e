"""The trainer every method shares: data -> normalisation -> split -> model -> AdamW loop.

Single process by default; under ``torchrun`` (``WORLD_SIZE > 1``) it runs data-parallel
with DDP (gloo on CPU, NCCL on GPU). Batches are a pure function of ``(seed, step)``: each
epoch is a seeded permutation and rank ``r`` of ``W`` takes every ``W``-th index of the
global batch, so

* ``--resume`` continues exactly where a run stopped (moments and RNG are restored), and
* ``W`` processes with per-rank batch ``B / W`` follow the same trajectory as one process
  with batch ``B`` (DDP averages the gradients), up to float rounding.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from csp_core.dataset import DatasetError
from csp_core.interrupts import StopSignals
from csp_core.split_selection import episode_chunks, mean_power_spectrum, parse_rule, select_split
from csp_training.checkpoint import (
    CheckpointError,
    load_policy,
    load_training_state,
    read_checkpoint,
    save_checkpoint,
)
from csp_training.config import TrainConfig, load_config
from csp_training.data import (
    DemoSet,
    SampleArrays,
    StepBatches,
    build_samples,
    load_demos,
    split_by_episode,
    step_loader,
)
from csp_training.language import build_language
from csp_training.methods import get_method
from csp_training.model import cosine_lr
from csp_training.normalization import Normalization, compute_normalization
from csp_training.policy import Policy, PolicyMeta
from csp_training.run_lock import RunLock, RunLockedError

LOG_FILE = "train_log.jsonl"

__all__ = [
    "LOG_FILE",
    "TrainError",
    "TrainInterrupted",
    "TrainRequest",
    "TrainResult",
    "evaluate_loss",
    "prepare",
    "train",
]


class TrainError(RuntimeError):
    """A training run cannot start or continue (bad data, bad resume, bad config)."""


class TrainInterrupted(Exception):
    """SIGINT / SIGTERM stopped the run between two steps; ``step`` is what the checkpoint
    in ``out`` holds (None: stopped before the first step, nothing saved)."""

    def __init__(self, signal_name: str, step: int | None, out: Path) -> None:
        super().__init__(f"{signal_name} at step {step}")
        self.signal_name = signal_name
        self.step = step
        self.out = out


@dataclass
class TrainRequest:
    datasets: list[str]
    method: str
    chunk: int
    out: Path
    split: str | int = "auto"
    config: str = "small"
    steps: int | None = None
    seed: int = 0
    resume: bool = False
    obs_keys: list[str] | None = None
    spectral_dims: list[int] | None = None
    language: str = "auto"
    device: str = "auto"
    overrides: dict[str, Any] = field(default_factory=dict)
    show_progress: bool = True
    stop_after: int | None = None  # run at most this many steps now; --resume continues


@dataclass
class TrainResult:
    checkpoint: str
    method: str
    chunk: int
    split: int | None
    steps: int
    final_loss: float
    val_loss: float | None
    samples_per_s: float
    language: str
    world_size: int
    seconds: float
    split_info: dict[str, Any] | None = None
    data_wait_share: float | None = None  # fraction of step time spent waiting for a batch
    obs_keys: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Prepared:
    """Everything before the first step; also used by tests and the bench directly."""

    demos: DemoSet
    meta: PolicyMeta
    cfg: TrainConfig
    norm: Normalization
    train: SampleArrays
    val: SampleArrays
    train_targets: dict[str, np.ndarray]
    val_targets: dict[str, np.ndarray]
    lang_table: np.ndarray | None
    split_info: dict[str, Any] | None
    train_ids: list[int]
    val_ids: list[int]

    def new_policy(self) -> Policy:
        return Policy(self.meta, self.cfg, self.norm, self.lang_table)


def _targets(meta: PolicyMeta, norm: Normalization, chunks: np.ndarray) -> dict[str, np.ndarray]:
    if not meta.spec.spectral:
        return {"time": norm.time_targets(chunks)}
    out = {"coeff": norm.coeff_targets(chunks)}
    if meta.gripper_dims:
        out["gripper"] = norm.gripper_targets(chunks)
    return out


def _auto_split(
    demos: DemoSet, ids: list[int], k: int, dims: list[int], rule: str = "auto"
) -> tuple[int, dict[str, Any]]:
    """A named split rule (``auto``: the default one) on the *training* episodes (validation
    stays unseen)."""
    try:
        chunks = episode_chunks([demos.episodes[i].actions for i in ids], k, dims=dims)
        res = select_split(mean_power_spectrum(chunks), rule=parse_rule(rule))
    except ValueError as exc:
        raise TrainError(f"--split {rule} failed on the training episodes: {exc}") from None
    return res.split, {
        k_: v for k_, v in res.to_json().items() if k_ not in ("smoothed", "cumulative_energy")
    }


def prepare(req: TrainRequest, cfg: TrainConfig | None = None, resume_from: Any = None) -> Prepared:
    """Load and check the data, choose the split, fit the statistics."""
    spec = get_method(req.method)
    cfg = cfg or load_config(req.config, {"steps": req.steps, **req.overrides})
    if req.chunk < 2:
        raise TrainError(f"--chunk must be >= 2, got {req.chunk}")
    demos = load_demos(req.datasets, req.obs_keys, chunk=req.chunk)
    a = demos.action_dim
    dims = list(range(a - 1)) if req.spectral_dims is None else list(req.spectral_dims)
    if any(not 0 <= d < a for d in dims) or len(set(dims)) != len(dims):
        raise TrainError(
            f"--spectral-dims {dims} is not a set of action dims of {demos.files[0]} ({a}-D actions)"
        )
    if spec.spectral and not dims:
        raise TrainError(f"method {req.method!r} needs at least one spectral dim")
    train_ids, val_ids = split_by_episode(demos, cfg.val_fraction, req.seed)
    split_info = None
    if resume_from is not None:
        ck = resume_from
        split, norm = ck.meta.split, ck.norm
        lang_encoder, lang_dim = ck.meta.lang_encoder, ck.meta.lang_dim
        lang_table = None
        split_info = ck.info.get("split_info")
        if ck.meta.instructions != demos.instructions:
            raise TrainError(
                f"{ck.path}: checkpoint instructions differ from the datasets' (different files?)"
            )
    else:
        split = None
        if spec.spectral:
            if isinstance(req.split, str) and not req.split.strip().isdigit():
                split, split_info = _auto_split(demos, train_ids, req.chunk, dims, req.split)
            else:
                split = int(req.split)
                if not 0 < split < req.chunk:
                    raise TrainError(f"--split must satisfy 0 < split < chunk={req.chunk}, got {split}")
        lang = build_language(demos.instructions, req.language, cfg.lang_dim)
        lang_encoder, lang_dim, lang_table = lang.encoder, lang.dim, lang.table
        norm = None
    train = build_samples(demos, train_ids, req.chunk)
    val = build_samples(demos, val_ids, req.chunk)
    for ep in demos.episodes:  # the samples hold their own copies; keep one copy of every frame
        for o in demos.image_keys:
            ep.obs.pop(o.key, None)
    if norm is None:
        norm = compute_normalization(train.state, train.chunks, dims, cfg.coeff_norm)
    second_lang = spec.second_lang_default if cfg.second_stage_lang is None else bool(cfg.second_stage_lang)
    meta = PolicyMeta(
        method=req.method,
        chunk=req.chunk,
        split=split,
        action_dim=a,
        spectral_dims=dims,
        obs_keys=demos.obs_keys,
        instructions=demos.instructions,
        lang_encoder=lang_encoder,
        lang_dim=lang_dim,
        second_stage_lang=second_lang,
        control_hz=demos.control_hz,
    )
    try:
        meta.validate()
    except ValueError as exc:
        raise TrainError(str(exc)) from None
    return Prepared(
        demos=demos,
        meta=meta,
        cfg=cfg,
        norm=norm,
        train=train,
        val=val,
        train_targets=_targets(meta, norm, train.chunks),
        val_targets=_targets(meta, norm, val.chunks),
        lang_table=lang_table,
        split_info=split_info,
        train_ids=train_ids,
        val_ids=val_ids,
    )


class _TrainStep(torch.nn.Module):
    """What DDP wraps: language lookup inside ``forward`` so every parameter use is seen."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(
        self, state: torch.Tensor, images: list[torch.Tensor], lang_id: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        return self.policy(state, images, self.policy.language(lang_id))


class _Batches:
    """Global batch indices as a pure function of (seed, step)."""

    def __init__(self, n: int, batch: int, seed: int) -> None:
        self.n, self.batch, self.seed = n, min(batch, n), seed
        self.per_epoch = max(1, n // self.batch)
        self._epoch, self._perm = -1, torch.empty(0, dtype=torch.long)

    def __call__(self, step: int) -> torch.Tensor:
        epoch, offset = divmod(step, self.per_epoch)
        if epoch != self._epoch:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._perm, self._epoch = torch.randperm(self.n, generator=g), epoch
        return self._perm[offset * self.batch : (offset + 1) * self.batch]


def _tensors(arr: SampleArrays, targets: dict[str, np.ndarray], device: torch.device) -> dict[str, Any]:
    return {
        "state": torch.from_numpy(arr.state).to(device),
        "images": [torch.from_numpy(v).to(device) for v in arr.images.values()],
        "lang_id": torch.from_numpy(arr.lang_id).to(device),
        "targets": {k: torch.from_numpy(v).to(device) for k, v in targets.items()},
    }


def _take(
    t: dict[str, Any], idx: torch.Tensor
) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor, dict]:
    return (
        t["state"][idx],
        [im[idx] for im in t["images"]],
        t["lang_id"][idx],
        {k: v[idx] for k, v in t["targets"].items()},
    )


@torch.no_grad()
def evaluate_loss(policy: Policy, data: dict[str, Any], n: int, batch: int = 1024) -> dict[str, float] | None:
    """Mean validation loss (and its parts) over all ``n`` samples, in eval mode."""
    if n == 0:
        return None
    was = policy.training
    policy.eval()
    sums: dict[str, float] = {}
    for start in range(0, n, batch):
        idx = torch.arange(start, min(n, start + batch), device=data["state"].device)
        state, images, lang_id, tgt = _take(data, idx)
        total, parts = policy.loss(policy(state, images, policy.language(lang_id)), tgt)
        w = len(idx)
        sums["loss"] = sums.get("loss", 0.0) + float(total) * w
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + float(v) * w
    policy.train(was)
    return {k: v / n for k, v in sums.items()}


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _dist_setup(device: torch.device) -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    return rank, world


def _open_run(req: TrainRequest, out: Path) -> Any:
    """The checkpoint to resume (checked against the request), or None for a fresh run."""
    if not req.resume:
        if (out / "checkpoint.json").exists():
            raise TrainError(
                f"{out} already holds a checkpoint (use --resume to continue it, or another --out)"
            )
        return None
    try:
        ck = read_checkpoint(out)
    except CheckpointError as exc:
        raise TrainError(f"--resume: {exc}") from None
    for what, have, want in (("method", ck.meta.method, req.method), ("chunk", ck.meta.chunk, req.chunk)):
        if have != want:
            raise TrainError(f"--resume: {out} was trained with {what} {have!r}, not {want!r}")
    # the run's layout is the checkpoint's, whatever the flags say
    req.spectral_dims = list(ck.meta.spectral_dims)
    req.obs_keys = [o.key for o in ck.meta.obs_keys]
    return ck


def _truncate_log(path: Path, step: int) -> None:
    """Drop the log's records past ``step`` (written after the checkpoint a resume starts
    from), so the resumed run's records follow on without repeating a step."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            rec_step = int(json.loads(line)["step"])
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line of a killed run
        if rec_step <= step:
            keep.append(line)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(f"{line}\n" for line in keep))
    os.replace(tmp, path)


def _any_rank(flag: bool, world: int, device: torch.device) -> bool:
    """Whether any rank was asked to stop (each rank gets its own signal, at its own step)."""
    if world == 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def _run_config(req: TrainRequest, ck: Any) -> TrainConfig:
    if ck is None:
        return load_config(req.config, {"steps": req.steps, **req.overrides})
    cfg = ck.cfg
    if req.steps is not None:
        cfg.steps = req.steps
    return cfg


def _optimizer(policy: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with weight decay on matrices only (not on biases, norms or language rows)."""
    decay = [p for n, p in policy.named_parameters() if p.ndim >= 2 and "lang_embed" not in n]
    no_decay = [p for n, p in policy.named_parameters() if p.ndim < 2 or "lang_embed" in n]
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
        betas=(0.9, 0.95),
    )


def _run_info(req: TrainRequest, prep: Any, world: int) -> dict[str, Any]:
    """What the checkpoint records about the run (data, episodes of each split, versions)."""

    def names(ids: Sequence[int]) -> list[str]:
        return [f"{prep.demos.episodes[i].file}:{prep.demos.episodes[i].name}" for i in ids]

    return {
        "datasets": [str(Path(p).resolve()) for p in req.datasets],
        "env_args": prep.demos.env_args,
        "split_info": prep.split_info,
        "train_episodes": names(prep.train_ids),
        "val_episodes": names(prep.val_ids),
        "world_size": world,
        "torch": torch.__version__,
    }


def _mean_across(value: float, world: int, device: torch.device) -> float:
    if world == 1:
        return value
    t = torch.tensor([value], device=device)
    dist.all_reduce(t)
    return float(t) / world


class _BatchFeed:
    """Training batches by step, on the device.

    Low-dim runs keep every sample on the device and index it there; camera runs stream
    batches from loader workers, which gather, random-shift and hand over uint8 frames.
    Either way batch ``step`` depends only on the seed and the step, so a resumed run and a
    run with another worker count see the same batches.
    """

    def __init__(
        self,
        prep: Any,
        batches: Any,
        on_device: Any,
        cfg: TrainConfig,
        seed: int,
        rank: int,
        world: int,
        device: torch.device,
        steps: range,
    ) -> None:
        self.batches, self.on_device, self.rank, self.world, self.device = (
            batches,
            on_device,
            rank,
            world,
            device,
        )
        self.stream = None
        if on_device is None:
            source = StepBatches(
                prep.train,
                prep.train_targets,
                batches,
                seed=seed,
                rank=rank,
                world=world,
                shift=cfg.aug_shift,
            )
            self.stream = step_loader(
                source, steps, workers=cfg.loader_workers, prefetch=cfg.prefetch, pin=device.type == "cuda"
            )

    def __call__(self, step: int) -> tuple[Any, Any, Any, Any]:
        """``(state, images, lang_id, targets)`` of batch ``step`` (this rank's share)."""
        if self.stream is None:
            idx = self.batches(step)[self.rank :: self.world]
            return _take(self.on_device, idx.to(self.device))
        b = next(self.stream)
        dev = self.device
        images = [x.to(dev, non_blocking=True) for x in b["images"]]
        targets = {k: v.to(dev, non_blocking=True) for k, v in b["targets"].items()}
        return b["state"].to(dev, non_blocking=True), images, b["lang_id"].to(dev), targets

    def close(self) -> None:
        if self.stream is not None and hasattr(self.stream, "_shutdown_workers"):
            self.stream._shutdown_workers()


def train(req: TrainRequest) -> TrainResult:
    """Run (or resume) one training run; rank 0 holds ``out``'s lock (:mod:`.run_lock`) and
    writes the checkpoint and the JSONL log.

    SIGINT / SIGTERM stop the run at the next step boundary with a checkpoint of the last
    finished step, then raise :class:`TrainInterrupted`.
    """
    notice = "stopping after the current step with a checkpoint (again to quit at once, saving nothing)"
    if int(os.environ.get("RANK", "0")) != 0:
        with StopSignals() as stop:
            return _train(req, stop)
    try:
        # the signals are caught from the start: one during data loading stops the run
        # cleanly before its first step instead of surfacing as an error of whatever it hit
        with RunLock(req.out), StopSignals(notice) as stop:
            return _train(req, stop)
    except RunLockedError as exc:
        raise TrainError(str(exc)) from None


def _train(req: TrainRequest, stop: StopSignals) -> TrainResult:
    t_start = time.perf_counter()
    device = _device(req.device)
    rank, world = _dist_setup(device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    out = Path(req.out)
    ck = _open_run(req, out)
    cfg = _run_config(req, ck)
    torch.manual_seed(req.seed)
    try:
        prep = prepare(req, cfg, resume_from=ck)
    except DatasetError as exc:
        raise TrainError(str(exc)) from None
    policy = load_policy(out, expect_method=req.method)[0] if ck is not None else prep.new_policy()
    policy.to(device).train()
    step_mod = _TrainStep(policy)
    opt = _optimizer(policy, cfg)
    start = 0
    if ck is not None:
        load_training_state(ck, opt)
        start = ck.step
        if start >= cfg.steps:
            raise TrainError(f"--resume: {out} is already at step {start} >= --steps {cfg.steps}")
    runner: torch.nn.Module = step_mod
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        runner = DDP(step_mod, device_ids=[device.index] if device.type == "cuda" else None)

    n = len(prep.train)
    if n == 0:
        raise TrainError("no training samples (every episode went to validation?)")
    batches = _Batches(n, cfg.batch_size, req.seed)
    if batches.batch % world:
        raise TrainError(f"batch size {batches.batch} is not divisible by {world} processes")
    # Low-dim runs keep every sample on the device and index it there; camera runs stream
    # batches from loader workers, which gather, random-shift and hand over uint8 frames.
    train_t = None if prep.train.images else _tensors(prep.train, prep.train_targets, device)
    val_t = _tensors(prep.val, prep.val_targets, device)
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        _truncate_log(out / LOG_FILE, start)
    log = open(out / LOG_FILE, "a") if is_main else None  # noqa: SIM115 - closed in finally
    info = _run_info(req, prep, world)

    def write(rec: dict[str, Any]) -> None:
        if log is not None:
            log.write(json.dumps(rec) + "\n")
            log.flush()

    def checkpoint(step: int, extra: dict[str, Any]) -> None:
        if is_main:
            save_checkpoint(
                out, policy, opt, step=step, seed=req.seed, norm=prep.norm, info={**info, **extra}
            )

    from csp_core.cli import progress

    window: list[float] = []
    val_loss: float | None = None
    train_seconds = 0.0
    wait_seconds = 0.0
    samples = 0
    end = cfg.steps if req.stop_after is None else min(cfg.steps, start + req.stop_after)
    feed = _BatchFeed(prep, batches, train_t, cfg, req.seed, rank, world, device, range(start, end))
    bar = progress(
        range(start, end), total=end - start, desc=f"train {req.method}", enable=is_main and req.show_progress
    )
    last = start  # the last finished step: what an interrupt's checkpoint holds
    interrupted = False
    try:
        try:
            for step in bar:
                if _any_rank(stop.requested is not None, world, device):
                    interrupted = True
                    break
                t0 = time.perf_counter()
                state, images, lang_id, tgt = feed(step)
                wait_seconds += time.perf_counter() - t0
                lr = cosine_lr(step, cfg.lr, cfg.warmup_steps, cfg.steps)
                for g in opt.param_groups:
                    g["lr"] = lr
                out_d = runner(state, images, lang_id)
                loss, parts = policy.loss(out_d, tgt)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
                opt.step()
                value = float(loss.detach())
                if not np.isfinite(value):
                    raise TrainError(f"loss became {value} at step {step} (lower the learning rate?)")
                train_seconds += time.perf_counter() - t0
                samples += int(lang_id.shape[0]) * world
                window = ([*window, value])[-cfg.log_every :]
                done = step + 1
                if done % cfg.log_every == 0 or done == end:
                    mean = _mean_across(float(np.mean(window)), world, device)
                    rec = {
                        "step": done,
                        "loss": mean,
                        **{f"loss_{k}": float(v) for k, v in parts.items()},
                    }
                    rec.update(
                        lr=lr,
                        samples_per_s=samples / max(train_seconds, 1e-9),
                        data_wait_share=wait_seconds / max(train_seconds, 1e-9),
                    )
                    write(rec)
                    if hasattr(bar, "set_postfix"):
                        bar.set_postfix(loss=f"{mean:.4f}")
                if is_main and (done % cfg.val_every == 0 or done == end):
                    v = evaluate_loss(policy, val_t, len(prep.val))
                    if v is not None:
                        val_loss = v["loss"]
                        write({"step": done, **{f"val_{k}": x for k, x in v.items()}})
                if done % cfg.checkpoint_every == 0 and done != end:
                    checkpoint(done, {"final_loss": float(np.mean(window)), "val_loss": val_loss})
                last = done
        except Exception:
            if stop.requested is None:
                raise
            # a Ctrl-C to the process group also ends the loader workers: the batch that
            # failed is the signal's doing, and the last finished step is still good
            interrupted = True
        if interrupted:
            if last > start:
                checkpoint(
                    last, {"final_loss": float(np.mean(window)), "val_loss": val_loss, "interrupted": True}
                )
            if world > 1:
                dist.barrier()
            saved = last if last > start or ck is not None else None
            raise TrainInterrupted(stop.requested or "a signal on another rank", saved, out)
        final = _mean_across(float(np.mean(window)) if window else float("nan"), world, device)
        rate = samples / max(train_seconds, 1e-9)
        wait_share = wait_seconds / max(train_seconds, 1e-9)
        checkpoint(
            end,
            {"final_loss": final, "val_loss": val_loss, "samples_per_s": rate, "data_wait_share": wait_share},
        )
        if world > 1:
            dist.barrier()
    finally:
        feed.close()
        if log is not None:
            log.close()
        if hasattr(bar, "close"):
            bar.close()
    if world > 1:
        dist.destroy_process_group()
    if is_main and req.show_progress:
        print(
            f"trained {req.method} for {end - start} steps ({rate:.0f} samples/s,"
            f" {100 * wait_share:.1f}% of the time waiting for data)",
            file=sys.stderr,
        )
    return TrainResult(
        checkpoint=str(out),
        method=req.method,
        chunk=req.chunk,
        split=prep.meta.split,
        steps=end,
        final_loss=final,
        val_loss=val_loss,
        samples_per_s=rate,
        language=prep.meta.lang_encoder,
        world_size=world,
        seconds=time.perf_counter() - t_start,
        split_info=prep.split_info,
        data_wait_share=wait_share,
        obs_keys=[o.key for o in prep.meta.obs_keys],
    )
