"""One `log(step, metrics)` call feeds metrics.jsonl, the image and video files (director/logger.py)."""

import json
import pathlib
import sys

import imageio.v3 as iio
import numpy as np
import pytest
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
    assert line.startswith("step 50/100") and "score 3" in line and "(+1 metrics in metrics.jsonl)" in line
    # One rate (the loop's fps), the update count and the world model's loss under their own names.
    logger.log(60, {"fps": 12.5, "train/updates": 1234.0, "train/model_loss_mean": 10.25})
    line = capsys.readouterr().out.strip()
    assert line == "step 60/100 | env steps/s 12.5 | updates 1,234 | model loss 10.25"


def test_csv_output_widens_its_header_and_drops_rows_after_a_resume(tmp_path):
    logger = Logger(tmp_path, outputs=("jsonl", "csv"))
    logger.log(10, {"a": 1.0})
    logger.log(20, {"a": 2.0, "b": float("nan")})
    logger.log(30, {"b": 3.0})
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    assert rows == ["step,a,b", "10,1.0,", "20,2.0,", "30,,3.0"]
    again = Logger(tmp_path, outputs=("jsonl", "csv"))  # a resumed run reads the header it wrote
    assert again.resume(20) == 1
    again.log(25, {"a": 4.0})
    assert (tmp_path / "metrics.csv").read_text().splitlines() == ["step,a,b", "10,1.0,", "20,2.0,", "25,4.0,"]


def test_csv_output_drops_a_row_cut_by_a_crash_instead_of_appending_onto_it(tmp_path):
    logger = Logger(tmp_path, outputs=("jsonl", "csv"))
    logger.log(10, {"a": 1.0})
    logger.log(20, {"a": 2.5})
    path = tmp_path / "metrics.csv"
    path.write_bytes(path.read_bytes()[:-3])  # the last row cut within its value: "20,2."
    again = Logger(tmp_path, outputs=("jsonl", "csv"))
    again.resume(20)
    again.log(30, {"a": 3.0})
    assert path.read_text().splitlines() == ["step,a", "10,1.0", "30,3.0"]


class FakeWandb:
    """The part of the wandb module the logger uses, recording every call."""

    def __init__(self):
        self.calls = []
        self.util = type("util", (), {"generate_id": staticmethod(lambda: "abc123")})
        fake = self

        class Run:
            def log(self, data, step):
                fake.calls.append(("log", step, data))

            def finish(self):
                fake.calls.append(("finish",))
        self.Run = Run

    def init(self, **kwargs):
        self.calls.append(("init", kwargs))
        return self.Run()

    def Image(self, array):
        return ("image", array.shape)

    def Video(self, path, fps, format):
        return ("video", pathlib.Path(path).name, fps, format)


def test_wandb_output_logs_scalars_images_videos_and_keeps_its_run_id(tmp_path, monkeypatch):
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    Logger(tmp_path, outputs=("jsonl", "wandb")).close()  # a start that fails before its first record
    assert fake.calls == [] and not (tmp_path / "wandb_id").exists()
    logger = Logger(tmp_path, outputs=("jsonl", "wandb"), wandb_project="proj", config={"seed": 3})
    logger.log(5, {"x": 1.0, "y": float("inf"), "pic": np.zeros((4, 4, 3), np.uint8),
                   "clip": np.zeros((2, 4, 4, 3), np.uint8)})
    logger.close()
    init = fake.calls[0]
    assert init[0] == "init" and init[1]["project"] == "proj" and init[1]["id"] == "abc123"
    assert init[1]["resume"] == "allow" and init[1]["config"] == {"seed": 3}
    logged = [c for c in fake.calls if c[0] == "log"]
    assert ("log", 5, {"pic": ("image", (4, 4, 3))}) in logged
    assert ("log", 5, {"clip": ("video", "clip_000000000005.mp4", 20, "mp4")}) in logged
    assert ("log", 5, {"x": 1.0}) in logged  # non-finite values are left out
    assert fake.calls[-1] == ("finish",)
    assert (tmp_path / "wandb_id").read_text() == "abc123"
    fake.util.generate_id = staticmethod(lambda: "other")
    Logger(tmp_path, outputs=("jsonl", "wandb")).log(6, {"x": 2.0})
    assert fake.calls[-2][1]["id"] == "abc123"  # a resumed run continues the same W&B run


def test_an_unknown_output_or_a_missing_wandb_is_a_config_error(tmp_path, monkeypatch):
    from director.config import ConfigError
    with pytest.raises(ConfigError, match="unknown output csvv; known: terminal"):
        Logger(tmp_path, outputs=("csvv",))
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'director-rl\[wandb\]'"):
        Logger(tmp_path, outputs=("wandb",))
