"""One `log(step, metrics)` call feeds metrics.jsonl, the image and video files (director/logger.py)."""

import json

import imageio.v3 as iio
import numpy as np
import torch

from director.logger import Logger, to_scalar, to_uint8


def test_to_scalar_takes_numbers_and_one_element_arrays_only():
    assert to_scalar(torch.tensor(2.5)) == 2.5 and to_scalar(np.float32(1.5)) == 1.5 and to_scalar(True) == 1.0
    assert to_scalar(np.array([[3.0]])) == 3.0 and to_scalar(torch.ones(1, dtype=torch.bfloat16)) == 1.0
    assert to_scalar(torch.ones(2)) is None and to_scalar(np.zeros((2, 2))) is None and to_scalar("x") is None


def test_to_uint8_scales_floats_and_makes_grey_rgb():
    frames = to_uint8(np.array([[[[0.0], [1.0]], [[0.5], [2.0]]]], np.float32))  # [1, 2, 2, 1]
    assert frames.dtype == np.uint8 and frames.shape == (1, 2, 2, 3)
    assert frames[0, :, :, 0].tolist() == [[0, 255], [127, 255]]


def test_log_routes_scalars_images_and_videos(tmp_path):
    logger = Logger(tmp_path, terminal=False, tensorboard=False)
    video = np.zeros((4, 8, 8, 3), np.uint8)
    video[2] = 200
    image = np.full((8, 16, 3), 0.5, np.float32)
    logger.log(12, {"train/loss": torch.tensor(0.25), "nan": float("nan"), "episode/policy_image": video,
                    "report/goal_strip": image})
    logger.log(20, {"train/loss": 0.5})
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert records == [{"step": 12, "train/loss": 0.25, "nan": None}, {"step": 20, "train/loss": 0.5}]
    frames = iio.imread(tmp_path / "videos" / "episode_policy_image_000000000012.mp4")
    assert frames.shape == (4, 8, 8, 3) and frames[2].mean() > 150 > frames[1].mean()
    png = iio.imread(tmp_path / "images" / "report_goal_strip_000000000012.png")
    assert png.shape == (8, 16, 3) and abs(int(png[0, 0, 0]) - 127) <= 1


def test_resume_drops_the_records_after_the_checkpoint(tmp_path):
    logger = Logger(tmp_path, terminal=False, tensorboard=False)
    for step in (10, 20, 30):
        logger.log(step, {"a": float(step)})
    assert Logger(tmp_path, terminal=False, tensorboard=False).resume(20) == 1
    assert [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [10, 20]


def test_terminal_line_shows_the_step_and_the_main_metrics(tmp_path, capsys):
    logger = Logger(tmp_path, total_steps=100, tensorboard=False)
    logger.log(50, {"episode/score": 3.0, "other": 1.0})
    line = capsys.readouterr().out.strip()
    assert line.startswith("step 50/100") and "score 3" in line and "(+1 metrics)" in line
