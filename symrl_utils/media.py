"""What a run shows beyond its tensorboard scalars: `--capture-video`'s recorder, `--track`'s W&B run, the saved
model (`--save-model`), `--eval-only`'s start and log. None of it changes what is learned: the recorder only watches,
W&B mirrors the scalars, and the saved model is written after the last checkpoint.
"""

import os

import cv2
import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

from symrl_utils.run import to_data


class VideoRecorder:
    """`--capture-video`: the first environment's episodes as MP4 files (OpenCV's mp4v; nothing to install) in
    `<run>/videos/episode-<n>.mp4`, at CleanRL's schedule (gymnasium's capped cubic one: episodes 0, 1, 8, 27, ...,
    729, then every 1000th). It only watches: the training transitions are the same with and without it."""

    def __init__(self, folder: str, fps: float, episode: int = 0):
        self.folder, self.fps, self.episode, self.video = folder, fps, episode, None

    def recording(self) -> bool:
        e = self.episode
        return self.video is not None or (round(e ** (1 / 3)) ** 3 == e if e < 1000 else e % 1000 == 0)

    def frame(self, image):
        """One frame of the current episode: HxW grey or HxWx3 RGB, uint8."""
        image = np.ascontiguousarray(image)
        if self.video is None:
            os.makedirs(self.folder, exist_ok=True)
            path = os.path.join(self.folder, f"episode-{self.episode}.mp4")
            self.video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, image.shape[1::-1])
        self.video.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR if image.ndim == 2 else cv2.COLOR_RGB2BGR))

    def end_episode(self):
        self.close()
        self.episode += 1

    def close(self):
        if self.video is not None:
            self.video.release()
            self.video = None


def start_tracking(args, run_path: str, wandb_id: str | None) -> str:
    """`--track`: CleanRL's Weights & Biases run: the tensorboard scalars mirrored, the Args as its config, the code
    saved, named like the run directory, kept in `<run>/wandb`. A resume continues the same W&B run (its id is in
    the checkpoint). The event files are not copied into the W&B run (save=False), so tensorboard sees them once."""
    import wandb

    wandb.tensorboard.patch(root_logdir=run_path, save=False)  # before the SummaryWriter exists
    run = wandb.init(
        project=args.wandb_project_name,
        entity=args.wandb_entity,
        config=vars(args),
        dir=run_path,
        name=os.path.basename(run_path),
        id=wandb_id,
        resume="allow",
        save_code=True,
    )
    return run.id


def open_writer(run_path: str, args, resumed_at: int | None, **derived) -> SummaryWriter:
    """The run's tensorboard writer. A fresh run logs its Args (and the `derived` sizes) as the `hyperparameters`
    table, which benchmark/report.py reads; a resume passes the step it resumed at, and purge_step hides any events
    a crashed process wrote after that checkpoint, so no step shows twice."""
    writer = SummaryWriter(run_path, purge_step=resumed_at + 1 if resumed_at is not None else None)
    if resumed_at is None:
        table = {**vars(args), **derived}
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in table.items()))
    return writer


def save_model(run_path: str, script: str, version: int, args: dict, global_step: int, **state) -> str:
    """`--save-model`: `<run>/model.pt`, the weights (and whatever else evaluating needs, e.g. the normaliser) with
    the Args, no optimizer; portable: `torch.load(path)["model"]` with torch's default `weights_only=True` (plain
    data: run.to_data), and `--eval-only --resume` evaluates it."""
    path = os.path.join(run_path, "model.pt")
    saved = {"script": script, "version": version, "kind": "model", "args": args, "global_step": global_step, **state}
    torch.save(to_data(saved), path)
    print(f"model saved to {path}")
    return path


def start_evaluation(args, checkpoint: dict, fps: float):
    """`--eval-only`'s start: the device (`--cuda`), the seed of its sampled actions (the same draws every time), and
    with `--capture-video` the recorder of `<run dir>/eval/videos/step-<step>` (else None)."""
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    torch.manual_seed(args.seed)
    folder = os.path.join(os.path.dirname(os.path.abspath(checkpoint["path"])), "eval", "videos")
    recorder = (
        VideoRecorder(os.path.join(folder, f"step-{checkpoint['global_step']}"), fps) if args.capture_video else None
    )
    return device, recorder


def log_evaluation(checkpoint: dict, returns, how: str, unit: str, recorder: VideoRecorder | None = None):
    """`--eval-only`'s result: `eval/episodic_return` (and its std) at the checkpoint's step in `<run dir>/eval`, and
    one line on stdout. `how` names the actions (`most probable actions`), `unit` what was played (`full games`); the
    `recorder` of `start_evaluation`, if any, is closed first."""
    if recorder is not None:
        recorder.close()
    step = checkpoint["global_step"]
    writer = SummaryWriter(os.path.join(os.path.dirname(os.path.abspath(checkpoint["path"])), "eval"))
    writer.add_scalar("eval/episodic_return", np.mean(returns), step)
    writer.add_scalar("eval/episodic_return_std", np.std(returns), step)
    writer.close()
    print(
        f"eval of {checkpoint['path']} (step {step}, {how}): mean return {np.mean(returns):.1f} +- "
        f"{np.std(returns):.1f} over {len(returns)} {unit}"
    )
