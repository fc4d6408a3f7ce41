"""--capture-video: the first environment's episodes become decodable MP4s under <run>/videos at CleanRL's schedule,
on each script's default backend, and the training is the same with and without it (same seed, same losses)."""

import glob
import os
import subprocess
import sys

import cv2
import fork_server
import pytest
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import sa2c_atari
import sa2c_continuous_discrete
import sppo_atari
import sppo_continuous_discrete

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

CASES = {
    "sppo_atari": (
        [
            "--num-envs",
            "2",
            "--num-steps",
            "64",
            "--num-minibatches",
            "2",
            "--update-epochs",
            "1",
            "--total-timesteps",
            "512",
            "--env-threads",
            "1",
        ],
        (84, 84),
    ),
    "sa2c_continuous_discrete": (
        [
            "--env-id",
            "LunarLanderContinuous",
            "--num-steps",
            "8",
            "--total-timesteps",
            "320",
            "--log-every",
            "5",
            "--eval-every",
            "0",
            "--eval-episodes",
            "1",
        ],
        (400, 600),
    ),
}


def run(script, *argv):
    p = subprocess.run(
        [*fork_server.command(), os.path.join(ROOT, f"{script}.py"), *argv],
        capture_output=True,
        text=True,
        timeout=300,
        env=fork_server.environment(dict(os.environ, OMP_NUM_THREADS="1")),
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]


def losses(run_dir):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars("losses/value_loss")]


@pytest.mark.parametrize("script", CASES)
def test_capture_video_writes_decodable_episodes_and_changes_no_transition(script, tmp_path):
    argv, (height, width) = CASES[script]
    run(script, *argv, "--run-dir", str(tmp_path), "--run-name", "video", "--capture-video")
    run(script, *argv, "--run-dir", str(tmp_path), "--run-name", "plain")
    videos = sorted(glob.glob(str(tmp_path / "video" / "videos" / "episode-*.mp4")))
    assert os.path.basename(videos[0]) == "episode-0.mp4"
    assert {os.path.basename(v) for v in videos} <= {"episode-0.mp4", "episode-1.mp4", "episode-8.mp4"}  # the schedule
    capture = cv2.VideoCapture(videos[0])
    ok, frame = capture.read()
    assert ok and frame.shape == (height, width, 3) and int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) > 10
    assert not os.path.exists(tmp_path / "plain" / "videos")
    assert losses(str(tmp_path / "video")) == losses(str(tmp_path / "plain"))  # bit for bit


def test_the_schedule_is_cleanrl_s():
    recorder = sppo_atari.VideoRecorder("unused", 15)
    scheduled = []
    for episode in range(3001):
        recorder.episode = episode
        if recorder.recording():
            scheduled.append(episode)
    assert scheduled == [k**3 for k in range(10)] + [1000, 2000, 3000]  # gymnasium's capped_cubic_video_schedule


def test_mujoco_renders_for_a_video_where_it_can(tmp_path):
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sppo_continuous_discrete, gymnasium as gym; "
            "e = gym.make('InvertedDoublePendulum-v4', render_mode='rgb_array'); e.reset(seed=0); e.render()",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if probe.returncode != 0:
        pytest.skip(
            f"MuJoCo cannot render here (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}): "
            f"{(probe.stderr.strip().splitlines() or ['?'])[-1]}"
        )
    run(
        "sppo_continuous_discrete",
        "--env-id",
        "InvertedDoublePendulum",
        "--num-steps",
        "64",
        "--num-minibatches",
        "1",
        "--update-epochs",
        "1",
        "--total-timesteps",
        "128",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
        "--run-dir",
        str(tmp_path),
        "--run-name",
        "r",
        "--capture-video",
    )
    ok, frame = cv2.VideoCapture(str(tmp_path / "r" / "videos" / "episode-0.mp4")).read()
    assert ok and frame.shape == (480, 480, 3)


def test_the_four_control_scripts_record_with_one_class():
    from symrl_utils import media

    scripts = (sppo_atari, sa2c_atari, sppo_continuous_discrete, sa2c_continuous_discrete)
    assert all(m.VideoRecorder is media.VideoRecorder for m in scripts)
