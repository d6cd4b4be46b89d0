"""Diffusion Policy training: AdamW, cosine LR with warm-up, EMA, validation, resumable atomic checkpoints."""

from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import torch
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from tqdm import tqdm

from rtidp.config import PolicyConfig
from rtidp.data.dataset import WindowDataset, build_dataset
from rtidp.model.checkpoint import (
    FORMAT,
    VERSION,
    CheckpointError,
    config_of,
    atomic_save,
    group,
    load_policy,
    policy_from_tensors,
    policy_tensors,
    read_file,
    save_policy,
)
from rtidp.model.init_from import init_from_dp
from rtidp.model.policy import DiffusionPolicy
from rtidp.paths import pid_alive, write_atomic

LOG_EVERY = 50
log = logging.getLogger(__name__)
RUN_FILES = ("latest.safetensors", "policy.safetensors", "log.jsonl")
WRITTEN = (*RUN_FILES, "loss.png", "config.json", "snapshots")
"""Everything a run writes in its folder (what --overwrite clears, and what may not be one of its inputs)."""
_TMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp$")


def existing_run_files(out: str | Path) -> list[str]:
    """The files of a training run already in `out` (a new run there would overwrite them)."""
    return [f for f in RUN_FILES if (Path(out) / f).exists()]


def clear_run(out: str | Path) -> None:
    """Remove a run's files (latest, policy, log, loss plot, config, snapshots) from `out`, as --overwrite asks."""
    out = Path(out)
    for f in WRITTEN[:-1]:
        (out / f).unlink(missing_ok=True)
    snaps = out / "snapshots"
    if snaps.is_dir():
        for f in snaps.glob("*.safetensors"):
            f.unlink()


def clean_stale_tmp(out: Path) -> list[Path]:
    """Remove temporary files of interrupted atomic saves (`.<name>.<pid>.tmp` of a dead process) under `out`."""
    removed = []
    for d in (out, out / "snapshots"):
        if not d.is_dir():
            continue
        for f in d.iterdir():
            m = _TMP.match(f.name)
            stale = (m and int(m.group("pid")) != os.getpid() and not pid_alive(int(m.group("pid")))) or f.name == "loss.tmp.png"
            if stale and f.is_file():
                f.unlink()
                removed.append(f)
    return removed


class Trainer:
    """Owns the policy, optimiser, LR schedule, EMA and RNG streams of one run; `run` trains to max_steps."""

    def __init__(self, cfg: PolicyConfig, out_dir: str | Path, data: WindowDataset | None = None) -> None:
        self.cfg = cfg
        self.out = Path(out_dir)
        tc = cfg.train
        torch.set_num_threads(tc.num_threads)
        torch.manual_seed(tc.seed)
        self.data = data or build_dataset(cfg)
        self.policy = DiffusionPolicy(cfg)
        self.policy.set_normalizers(self.data.obs, self.data.action)
        if tc.init_from:
            init_from_dp(self.policy, load_policy(tc.init_from))
        self.loss = self.policy.kind.objective(self.policy, load_policy)
        self.nets = self.policy.networks()
        self.optimizer = torch.optim.AdamW(
            self.parameters(), lr=tc.lr, betas=tuple(tc.betas), eps=tc.eps, weight_decay=tc.weight_decay
        )
        self.lr_scheduler = get_cosine_schedule_with_warmup(self.optimizer, tc.warmup_steps, tc.max_steps)
        self.ema = EMAModel(
            self.parameters(), decay=tc.ema_max_decay, use_ema_warmup=True, power=tc.ema_power
        )
        self.batch_gen = torch.Generator().manual_seed(tc.seed)
        self.step = 0
        self.wall_time = 0.0
        self.log: list[dict[str, float]] = []

    # ----- state -----
    def parameters(self) -> list[torch.nn.Parameter]:
        """Every trained parameter (network, then an image policy's encoder), in the optimiser's and EMA's order."""
        return [p for net in self.nets.values() for p in net.parameters()]

    def _named_parameters(self) -> list[tuple[str, str]]:
        return [(g, n) for g, net in self.nets.items() for n, _ in net.named_parameters()]

    def ema_weights(self) -> dict[str, dict[str, torch.Tensor]]:
        """The EMA state of each network group (buffers as trained)."""
        weights: dict[str, dict[str, torch.Tensor]] = {g: dict(net.named_buffers()) for g, net in self.nets.items()}
        for (g, n), p in zip(self._named_parameters(), self.ema.shadow_params):
            weights[g][n] = p.detach().clone()
        return weights

    def save(self, path: Path) -> None:
        tensors = policy_tensors(self.policy, self.ema_weights())
        tensors.update(policy_tensors(self.policy, prefix="train_"))
        opt = self.optimizer.state_dict()
        for i, st in opt["state"].items():
            for k, v in st.items():
                tensors[f"optim/{i}/{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
        tensors["rng/torch"] = torch.get_rng_state()
        tensors["rng/batch"] = self.batch_gen.get_state()
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "kind": "train",
            "config": self.cfg.to_dict(),
            "info": {"step": self.step, "wall_time_s": round(self.wall_time, 1)},
            "step": self.step,
            "wall_time_s": self.wall_time,
            "ema_optimization_step": self.ema.optimization_step,
            "optim_param_groups": opt["param_groups"],
            "lr_scheduler": self.lr_scheduler.state_dict(),
            "log": self.log,
        }
        atomic_save(tensors, meta, path)

    def load(self, path: str | Path) -> None:
        """Restore weights, EMA, optimiser, LR schedule, step and RNG states from a training checkpoint."""
        path = Path(path)
        tensors, meta = read_file(path)
        if meta.get("kind") != "train":
            raise CheckpointError(f"{path}: metadata field 'kind' is {meta.get('kind')!r}; --resume needs a training checkpoint")
        saved = config_of(path, meta)
        c = self.cfg
        differ = _differences(saved, c, ("model", "noise", "data", "method", "vision"))
        if differ:
            hint = f" (it was trained on --dataset {saved.data.path})" if "data.path" in differ else ""
            raise CheckpointError(f"{path}: the run's config differs from the checkpoint's in {', '.join(differ)}{hint}")
        ema_policy = policy_from_tensors(path, tensors, meta)
        raw = policy_from_tensors(path, tensors, meta, prefix="train_")
        for name, net in self.nets.items():
            net.load_state_dict(raw.networks()[name].state_dict())
        self.policy.obs_normalizer.load_state_dict(raw.obs_normalizer.state_dict())
        self.policy.action_normalizer.load_state_dict(raw.action_normalizer.state_dict())
        ema_state = {(g, n): p for g, net in ema_policy.networks().items() for n, p in net.named_parameters()}
        for shadow, key in zip(self.ema.shadow_params, self._named_parameters()):
            shadow.copy_(ema_state[key].detach())
        self.ema.optimization_step = int(meta["ema_optimization_step"])
        state: dict[int, dict[str, Any]] = {}
        for k, v in group(tensors, "optim").items():
            i, name = k.split("/", 1)
            state.setdefault(int(i), {})[name] = v
        try:
            self.optimizer.load_state_dict({"state": state, "param_groups": meta["optim_param_groups"]})
        except (ValueError, KeyError) as e:
            raise CheckpointError(f"{path}: optimizer state does not match the model: {e}") from e
        self.lr_scheduler.load_state_dict(meta["lr_scheduler"])
        torch.set_rng_state(tensors["rng/torch"])
        self.batch_gen.set_state(tensors["rng/batch"])
        self.step = int(meta["step"])
        self.wall_time = float(meta["wall_time_s"])
        self.log = list(meta.get("log", []))

    # ----- training -----
    def train_step(self) -> float:
        tc = self.cfg.train
        idx = torch.randint(len(self.data.train_windows), (tc.batch_size,), generator=self.batch_gen)
        obs, action = self.data.batch(self.data.train_windows, idx)
        self.policy.train()
        loss = self.loss(obs, action)
        if not math.isfinite(loss.item()):
            raise FloatingPointError(f"training loss became {loss.item()} at step {self.step}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.lr_scheduler.step()
        self.ema.step(self.parameters())
        self.step += 1
        return loss.item()

    @torch.no_grad()
    def val_loss(self) -> float | None:
        """Mean loss over fixed validation batches (its own RNG, so training's streams are untouched)."""
        n = len(self.data.val_windows)
        if n == 0:
            return None
        gen = torch.Generator().manual_seed(0)
        self.policy.eval()
        losses = []
        bs = self.cfg.train.batch_size
        for _ in range(self.cfg.train.val_batches):
            idx = torch.randint(n, (min(bs, n),), generator=gen)
            obs, action = self.data.batch(self.data.val_windows, idx)
            losses.append(self.loss(obs, action, generator=gen).item())
        return float(sum(losses) / len(losses))

    def run(self, max_steps: int | None = None, progress: bool = True) -> Path:
        """Train until `max_steps` (default: the config's), checkpointing to out/latest.safetensors."""
        tc = self.cfg.train
        stop = min(max_steps or tc.max_steps, tc.max_steps)
        self.out.mkdir(parents=True, exist_ok=True)
        for f in clean_stale_tmp(self.out):
            log.info("removed %s (left by an interrupted save)", f)
        self.cfg.save(self.out / "config.json")
        latest = self.out / "latest.safetensors"
        if tc.snapshot_every and self.step and self.step % tc.snapshot_every == 0:
            self.snapshot(only_if_missing=True)  # re-made if the run was killed while writing it
        bar = tqdm(total=stop, initial=self.step, desc="train", unit="step", disable=not progress, dynamic_ncols=True)
        window: list[float] = []
        last_val = next((e["val_loss"] for e in reversed(self.log) if "val_loss" in e), float("nan"))
        t_last = time.perf_counter()
        with bar:  # closed (its line ended) before an interrupt's message is printed
            while self.step < stop:
                window.append(self.train_step())
                now = time.perf_counter()
                self.wall_time += now - t_last
                t_last = now
                bar.update(1)
                at_checkpoint = self.step % tc.checkpoint_every == 0 or self.step == stop
                if self.step % LOG_EVERY == 0 or at_checkpoint:
                    entry: dict[str, float] = {
                        "step": self.step,
                        "loss": sum(window) / len(window),
                        "lr": self.lr_scheduler.get_last_lr()[0],
                        "wall_time_s": round(self.wall_time, 1),
                    }
                    window = []
                    if self.step % tc.val_every == 0 or self.step == stop:
                        v = self.val_loss()
                        if v is not None:
                            entry["val_loss"] = last_val = v
                    self.log.append(entry)
                    bar.set_postfix(loss=f"{entry['loss']:.4f}", val=f"{last_val:.4f}")
                if at_checkpoint:
                    self.save(latest)
                    self.write_log()
                if tc.snapshot_every and self.step % tc.snapshot_every == 0:
                    self.snapshot()
        save_policy(self.out / "policy.safetensors", self.policy, self.ema_weights(),
                    step=self.step, wall_time_s=round(self.wall_time, 1))
        return self.out / "policy.safetensors"

    def snapshot(self, only_if_missing: bool = False) -> Path:
        """The EMA policy at the current step, under out/snapshots/."""
        path = self.out / "snapshots" / f"step_{self.step:06d}.safetensors"
        if not (only_if_missing and path.exists()):
            save_policy(path, self.policy, self.ema_weights(), step=self.step, wall_time_s=round(self.wall_time, 1))
        return path

    def write_log(self) -> None:
        write_atomic(self.out / "log.jsonl", "".join(json.dumps(e) + "\n" for e in self.log))
        plot_loss(self.log, self.out / "loss.png")


def plot_loss(log: list[dict[str, float]], path: Path) -> None:
    """Training and validation loss against step, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not log:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([e["step"] for e in log], [e["loss"] for e in log], label="train")
    val = [e for e in log if "val_loss" in e]
    if val:
        ax.plot([e["step"] for e in val], [e["val_loss"] for e in val], "o-", label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("epsilon MSE")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def _differences(a: Any, b: Any, parts: tuple[str, ...]) -> list[str]:
    """The dotted names of `parts` (fields of two configs, one level down where both are dataclasses) that differ."""
    out = []
    for part in parts:
        x, y = getattr(a, part), getattr(b, part)
        if is_dataclass(x) and is_dataclass(y) and type(x) is type(y):
            out += [f"{part}.{f.name}" for f in fields(x) if getattr(x, f.name) != getattr(y, f.name)]
        elif x != y:
            out.append(part)
    return out
