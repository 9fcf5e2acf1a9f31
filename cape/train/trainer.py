"""`cape train`: AdamW + cosine schedule on goal-convergent batches, with validation and exact resume.

Runs on one process, or on several through `torchrun` (DistributedDataParallel; gloo on CPU, nccl on GPU).
Files in `out`: model.safetensors (latest model), train_state.safetensors (optimizer + step),
log.jsonl (one line per logged step), curve.png (loss and accuracy). The model and training state are saved
as a consistent pair (cape/train/state.py `save_pair`), and `--resume` checks that they agree.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from cape.atomic import remove_stale_temps
from cape.checkpoint import load_checkpoint
from cape.config import CapeConfig
from cape.contract import ActionContract, dataset_contract
from cape.data.format import Dataset, open_dataset
from cape.data.negatives import HardNegatives, hard_negatives_for
from cape.data.sampler import GroupSampler, SamplerConfig
from cape.data.split import Split, action_stats, split_episodes
from cape.envs import env_of_generator
from cape.errors import CapeInputError
from cape.eval.retrieval import retrieval_eval
from cape.loss import LossConfig, goal_convergent_loss, inverse_loss
from cape.model import CapeModel
from cape.progress import progress_bar
from cape.train.config import TrainConfig
from cape.train.fine_tune import stats_warning, with_heads
from cape.train.forward import BranchForward, BranchInputs, branch_inputs
from cape.train.frame_targets import FrameTargets
from cape.train.frames import FrameSource, resize_frames
from cape.train.inverse import branch_pairs
from cape.train.latent_prediction import prediction_pairs, sigreg
from cape.train.mined_negatives import MinedConfig, MinedNegatives
from cape.train.run_folder import CURVE_FILE, LOG_FILE, MODEL_FILE, trim_log
from cape.train.start import fit_config_to_data, head_changes, resolve_start, robot_state_note
from cape.train.state import TRAIN_STATE, check_resume, load_train_state, save_pair
from cape.train.state_targets import StateTargets

__all__ = ["Trainer", "plot_curve"]


def data_contract(ds: Dataset) -> ActionContract:
    """The dataset's action contract, naming the registered environment its generator belongs to."""
    return replace(dataset_contract(ds), env=env_of_generator(ds.meta.info.get("generator")))


class Trainer:
    """Owns the model, optimizer, sampler and files of one training run."""

    def __init__(self, model_cfg: CapeConfig, data: str | Path, out: str | Path, cfg: TrainConfig,
                 resume: bool = False, pretrained: bool = True, metadata: dict | None = None,
                 init: str | Path | None = None, renormalize_actions: bool = False) -> None:
        """`resume`, `init` and the preset `model_cfg` compete for the starting point: `resolve_start` says
        which wins. `renormalize_actions`: with `init`, normalise actions with the new data's statistics."""
        self.cfg, self.out, self.renormalize_actions = cfg, Path(out), renormalize_actions
        self.rank, self.world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
        self.device = self._setup_device()
        if resume:
            self._prepare_resume()
        self.start = resolve_start(self.out, resume, init)
        self.notes = [f"start: {self.start.reason}"]  # printed once the run is set up (a failure prints its error)
        self._load_data(data)
        self.model = self._build_model(model_cfg, pretrained)
        self.model.set_action_contract(data_contract(self.ds))  # fine-tuned: the new data's contract
        self._build_training()
        self.metadata = {"data": str(data), "data_info": self.ds.meta.info, "train": asdict(cfg),
                         **(metadata or {}), "preset": self.model.config.name}  # fine-tuned: the checkpoint's
        if self.rank == 0:
            print("\n".join(self.notes), file=sys.stderr)

    def _load_data(self, data: str | Path) -> None:
        """The dataset, its train/validation split and (with --state-weight) the state targets."""
        cfg = self.cfg
        self.ds = open_dataset(data)
        torch.manual_seed(cfg.seed)
        self.split: Split = split_episodes(self.ds.num_episodes, cfg.val_fraction, seed=cfg.seed)
        self.targets = (StateTargets(self.ds, self.split.train, cfg.state_derived, cfg.state_motion_weight)
                        if cfg.state_weight > 0 else None)
        if self.targets is not None and (seen := robot_state_note(self.ds, self.targets.state_names)):
            self.notes.append(seen)

    def _build_training(self) -> None:
        """Frames, sampler, loss and optimizer for the built model; a resumed run's optimizer state and step."""
        cfg, model_cfg = self.cfg, self.model.config  # a resumed or fine-tuned model brings its own config
        self.frames = FrameSource(self.model, self.ds)
        self.hard = self._hard_negatives()
        self.frame_targets = self._frame_targets()
        self.sampler = GroupSampler(self.ds, self.split.train, SamplerConfig(
            model_cfg.horizon, cfg.n_group, cfg.group_size, cfg.pairing), seed=cfg.seed)
        self.loss_cfg = LossConfig(model_cfg.temperature, cfg.swap_negatives)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step, self.history = 0, []
        if self.start.source == "resume" and (self.out / TRAIN_STATE).exists():
            self.step, self.history = load_train_state(self.out / TRAIN_STATE, self.opt)
        self.forward = self._wrap(BranchForward(self.model))

    def _hard_negatives(self) -> HardNegatives | MinedNegatives | None:
        """The run's extra negatives: rendered by the data's simulator, mined from its frames, or none."""
        cfg = self.cfg
        if (cfg.hard_negatives or cfg.mined_negatives) and self.frames.features:
            flag = "hard_negatives" if cfg.hard_negatives else "mined_negatives"
            raise CapeInputError(f"--{flag.replace('_', '-')} encodes new frames every step: use a trainable "
                                 "encoder (demo preset), not a frozen feature cache", flag)
        if cfg.hard_negatives:
            return hard_negatives_for(self.ds, cfg.seed)
        if cfg.mined_negatives:
            return MinedNegatives(self.model, self.frames.data, self.ds, list(self.split.train),
                                  MinedConfig(count=cfg.mined_negatives), cfg.seed)
        return None

    def _frame_targets(self) -> FrameTargets | None:
        """Every frame at the decoder's side, with the encoder's pixel normalisation (with --recon-weight)."""
        if not self.recon_size:
            return None
        size = self.model.config.recon_size
        frames = torch.from_numpy(self.ds.all_frames())
        small = torch.cat([resize_frames(frames[i:i + 1024], size) for i in range(0, len(frames), 1024)])
        return FrameTargets(small, self.model.encoder.mean, self.model.encoder.std, self.cfg.recon_foreground,
                            self.model.config.recon_orient)

    def _prepare_resume(self) -> None:
        """Rank 0 finishes or drops an interrupted save (and trims the log to it) before any rank reads the pair."""
        if self.rank == 0:
            step = check_resume(self.out / MODEL_FILE, self.out / TRAIN_STATE)
            for name in (LOG_FILE, CURVE_FILE):  # a kill while the log or curve was rewritten leaves a temp file
                remove_stale_temps(self.out, name)
            trim_log(self.out / LOG_FILE, step or 0)
        if torch.distributed.is_initialized():
            torch.distributed.barrier()

    def _setup_device(self) -> torch.device:
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            torch.distributed.init_process_group(backend)
        if torch.cuda.is_available():
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            return torch.device("cuda", local)
        return torch.device("cpu")

    def _build_model(self, model_cfg: CapeConfig, pretrained: bool) -> CapeModel:
        """The model of `self.start`: the resumed run's, the --init checkpoint's, or a new one of `model_cfg`."""
        if self.start.source == "resume":
            return load_checkpoint(self.start.path, pretrained_encoder=pretrained).train()
        if self.start.source == "init":
            return self._fine_tune_from(self.start.path, pretrained)
        model_cfg, notes = fit_config_to_data(model_cfg, self.ds, self.targets.names if self.targets else None,
                                              self.recon_size, self.cfg.recon_patches, self.inverse_hidden,
                                              self.cfg.recon_orient)
        self.notes += [f"config: {line}" for line in notes]
        model = CapeModel(model_cfg, pretrained=pretrained)
        mean, std = action_stats(self.ds, self.split.train)
        model.set_action_stats(torch.from_numpy(mean), torch.from_numpy(std))
        if self.targets is not None:
            model.set_state_stats(torch.from_numpy(self.targets.mean), torch.from_numpy(self.targets.std))
        return model

    def _fine_tune_from(self, path: Path, pretrained: bool) -> CapeModel:
        """The checkpoint's weights and action statistics: its action embedding was learned in those units."""
        if not path.is_file():
            raise CapeInputError(f"--init {path}: no such checkpoint file", "init")
        model = load_checkpoint(path, pretrained_encoder=pretrained).train()
        names = self.targets.names if self.targets is not None else None
        if names is not None and model.config.state_features not in ((), names):
            raise CapeInputError(f"--init {path} has state head {list(model.config.state_features)}, the data's "
                                 f"state features are {list(names)}: train from scratch", "init")
        if model.config.keypoints and self.cfg.inverse_weight > 0:
            raise CapeInputError(f"--init {path} has a keypoint net, and --inverse-weight trains its head on the state "
                                 "token alone: train without --inverse-weight, then `cape fit-inverse`", "init")
        if model.config.action_dim != self.ds.action_dim:
            raise CapeInputError(f"--init {path} takes {model.config.action_dim}-dim actions, the dataset has "
                                 f"{self.ds.action_dim}: fine-tune on data with the same action space", "init")
        model = self._add_heads(model, names)
        self._fit_action_stats(model, path)
        return model

    def _add_heads(self, model: CapeModel, names: tuple[str, ...] | None) -> CapeModel:
        """The --init model with the heads this run's objective trains and it lacks (a state head, a decoder)."""
        changes, _ = head_changes(model.config, names, self.recon_size, self.cfg.recon_patches, self.inverse_hidden,
                                  self.cfg.recon_orient)
        if not changes:
            return model
        config = model.config.replace(**changes)
        fresh = (f"; the frame decoder's last layer starts fresh ({config.recon_channels} channels)"
                 if "recon_orient" in changes else "")
        self.notes.append(f"config: --init gains {', '.join(changes)} (new heads, every other weight kept{fresh})")
        model = with_heads(model, config)
        if "state_features" in changes:
            model.set_state_stats(torch.from_numpy(self.targets.mean), torch.from_numpy(self.targets.std))
        return model

    @property
    def inverse_hidden(self) -> int:
        """The inverse head's width this run adds (0: no inverse loss)."""
        return self.cfg.inverse_hidden if self.cfg.inverse_weight > 0 else 0

    @property
    def recon_size(self) -> int:
        """The frame decoder's side this run trains (0: no reconstruction loss)."""
        return self.cfg.recon_size if self.cfg.recon_weight > 0 else 0

    def _fit_action_stats(self, model: CapeModel, path: Path) -> None:
        """Keep the checkpoint's action statistics (warning when the data's are far off), or adopt the data's."""
        mean, std = action_stats(self.ds, self.split.train)
        old = (model.action_mean.cpu().numpy(), model.action_std.cpu().numpy())
        if self.renormalize_actions:
            model.set_action_stats(torch.from_numpy(mean), torch.from_numpy(std))
        elif self.rank == 0 and (warning := stats_warning(str(path), old, (mean, std))):
            print(f"warning: {warning}", file=sys.stderr)

    def _wrap(self, module: BranchForward) -> torch.nn.Module:
        module.to(self.device)
        if self.world == 1:
            return module
        ids = [self.device.index] if self.device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(module, device_ids=ids)

    def train_step(self) -> dict[str, float]:
        """One optimisation step; returns loss, accuracy and learning rate."""
        cfg = self.cfg
        batch = self.sampler.batch(self.step, self.rank)
        window = self.model.normalize_actions(batch.window)
        inputs = branch_inputs(self.frames[batch.frame_index.reshape(-1)], window, batch.offsets, batch.group)
        if self.hard is not None and len(hard := self.hard.frames(batch.target_index, self.step)):
            inputs.hard = resize_frames(hard, self.model.config.image_size)
        inputs = _to(inputs, self.device)
        lr = cfg.lr_at(self.step)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.model.train()
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            u, s, state, z, hard, tokens = self.forward(inputs)
        out = goal_convergent_loss(u[0].float(), u[1].float(), batch.target_index.to(self.device), self.loss_cfg,
                                   s[0].float(), s[1].float(), inputs.swap_valid, hard.float())
        loss, logs = out.loss, {}
        if self.targets is not None:
            aux, logs = self.targets.loss(self.model.state_head, batch.frame_index.reshape(-1),
                                          inputs.lengths.reshape(-1), state, z)
            loss = loss + cfg.state_weight * aux
        if self.frame_targets is not None:
            frames = self.frame_targets.batch(batch.frame_index.reshape(-1), inputs.lengths.reshape(-1), z.shape[1],
                                              self.device)
            aux, drawn = frames.loss(self.model.reconstruct, state, z)
            loss, logs = loss + cfg.recon_weight * aux, {**logs, **drawn}
            if self.model.config.recon_patches:
                aux, drawn = frames.patch_loss(self.model.recon_patches, tokens)
                loss, logs = loss + cfg.recon_weight * aux, {**logs, **drawn}
        if cfg.predict_weight > 0:
            aux, drawn = self._latent_prediction(state, z, batch.offsets)
            loss, logs = loss + aux, {**logs, **drawn}
        if cfg.inverse_weight > 0:
            aux = self._inverse(state, inputs.actions, batch.offsets)
            loss, logs = loss + cfg.inverse_weight * aux, {**logs, "inverse_loss": aux.item()}
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.opt.step()
        self.step += 1
        return {"loss": out.loss.item(), "accuracy": out.accuracy.item(), "lr": lr, **logs}

    def _latent_prediction(self, state: torch.Tensor, z: torch.Tensor,
                           offsets: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """state (2B, d), z (2B, H, d), offsets (2, B) -> the weighted prediction + SIGReg loss, and its logs."""
        cfg, state = self.cfg, state.float()
        predicted, target = prediction_pairs(state, z.float(), offsets)
        mse = ((predicted - target) ** 2).mean()
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.step)  # resumes draw alike
        reg = sigreg(state, cfg.sigreg_directions, generator)
        logs = {"predict_loss": mse.item(), "sigreg": reg.item()}
        return cfg.predict_weight * mse + cfg.sigreg_weight * reg, logs

    def _inverse(self, state: torch.Tensor, actions: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """state (2B, d), actions (2, B, H, A), offsets (2, B) -> the inverse head's loss on the branch pairs."""
        z, goal, steps, target = branch_pairs(state.float(), actions.float(), offsets)
        if not len(steps):  # every sample's branches start at one frame: nothing to name
            return state.sum() * 0.0
        return inverse_loss(self.model.inverse(z, goal, steps), target, steps)

    def validate(self) -> dict[str, float]:
        episodes = list(self.split.val[: self.cfg.val_episodes])
        self.model.eval()
        res = retrieval_eval(self.model, self.ds, episodes, horizons=(1, self.model.config.horizon), ks=(1,))
        h = self.model.config.horizon
        return {"val_hit1_h1": res.hits["cape"][1][1], f"val_hit1_h{h}": res.hits["cape"][h][1],
                f"val_zero_hit1_h{h}": res.hits["zero_action"][h][1]}

    def save(self) -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        meta = {**self.metadata, "step": self.step, "history_tail": self.history[-3:]}
        save_pair(self.model, self.out / MODEL_FILE, self.out / TRAIN_STATE, self.opt, self.step, self.history, meta)

    def run(self, progress: bool = True) -> list[dict]:
        """Train to `cfg.steps`, validating and checkpointing on the way; returns the history."""
        cfg = self.cfg
        bar = progress_bar(total=cfg.steps, initial=self.step, disable=not progress or self.rank != 0, desc="train",
                           unit="step")
        t0, samples0 = time.perf_counter(), self.step
        while self.step < cfg.steps:
            rec = self.train_step()
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                rate = (self.step - samples0) * cfg.n_group * cfg.group_size * self.world / (time.perf_counter() - t0)
                rec.update(step=self.step, samples_per_s=rate)
                if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                    rec.update(self.validate())
                self.history.append(rec)
                bar.set_postfix(loss=f"{rec['loss']:.3f}", acc=f"{rec['accuracy']:.2f}",
                                **({"state": f"{rec['state_loss']:.3f}"} if "state_loss" in rec else {}))
                self._log(rec)
            if self.step % cfg.ckpt_every == 0 or self.step == cfg.steps:
                self.save()
        bar.close()
        if self.rank == 0:
            plot_curve(self.history, self.out / CURVE_FILE)
        return self.history

    def _log(self, rec: dict) -> None:
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            with (self.out / LOG_FILE).open("a") as f:
                f.write(json.dumps(rec) + "\n")


def _to(x: BranchInputs, device: torch.device) -> BranchInputs:
    for name, value in vars(x).items():
        if value is not None:
            setattr(x, name, value.to(device))
    return x


def plot_curve(history: list[dict], path: Path) -> None:
    """Loss and in-batch accuracy against step, validation Hit@1 where measured."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = np.array([r["step"] for r in history])
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(steps, [r["loss"] for r in history])
    a.set(xlabel="step", ylabel="loss", title="goal-convergent InfoNCE")
    b.plot(steps, [r["accuracy"] for r in history], label="in-batch top-1")
    for key in sorted({k for r in history for k in r if k.startswith("val_hit1")}):
        pts = [(r["step"], r[key] / 100) for r in history if key in r]
        b.plot(*zip(*pts, strict=True), marker="o", label=key)
    b.set(xlabel="step", ylabel="accuracy", ylim=(0, 1))
    b.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
