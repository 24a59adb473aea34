"""One `log(step, metrics)` call feeds the chosen outputs: the terminal, metrics.jsonl, TensorBoard, metrics.csv
and Weights & Biases (config `logger.outputs`).

Scalars (numbers, 0-d arrays and tensors) go everywhere; videos ([T, H, W, C]
uint8 or float in [0, 1]) go to TensorBoard as animated GIFs and to
`logdir/videos/<name>_<step>.mp4`; images ([H, W, C]) go to TensorBoard and to
`logdir/images/<name>_<step>.png`.
`metrics.jsonl` holds one JSON object per call: `step` plus the scalar names
and values (non-finite values as null). Each record is appended whole or not at
all; `Logger.resume(step)` drops the records and TensorBoard events after a
checkpoint's step, so a resumed run neither repeats nor skips steps, and
continues the run's one event file. `metrics.csv` has a column per metric (the file is rewritten when a new metric
appears) and an empty cell where a record lacks one.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from director.checkpoint import StorageError, append_bytes, atomic_write_bytes, check_writable, storage_error, sync_file
from director.console import say


def to_scalar(value: Any) -> float | None:
    """A float for scalar-like values, else None."""
    if hasattr(value, "detach"):
        value = value.detach()
        if value.numel() != 1:
            return None
        return float(value.float().cpu().item())
    if isinstance(value, (bool, int, float, np.number, np.bool_)):
        return float(value)
    if isinstance(value, np.ndarray) and value.size == 1:
        return float(value.reshape(()))
    return None


def to_uint8(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.dtype != np.uint8:
        frames = (np.clip(frames, 0, 1) * 255).astype(np.uint8)
    if frames.shape[-1] == 1:
        frames = np.repeat(frames, 3, -1)
    return frames


def encode_gif(frames: np.ndarray, fps: int = 20, max_frames: int = 400) -> bytes:
    """An animated GIF; long videos keep every k-th frame so at most `max_frames` remain.

    Each frame is quantised with the fast octree method: the default median cut
    took ~0.15 s per frame, which made a 2000-step episode video cost minutes.
    """
    import io

    from PIL import Image
    frames = to_uint8(frames)
    stride = max(1, -(-len(frames) // max_frames))
    frames = frames[::stride]
    images = [Image.fromarray(f).quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
              for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=int(1000 * stride / fps), loop=0)
    return buffer.getvalue()


def write_mp4(path: str | pathlib.Path, frames: np.ndarray, fps: int = 20) -> None:
    """Writes an H.264 MP4 atomically (frames [T, H, W, C])."""
    import imageio.v3 as iio
    frames = to_uint8(frames)
    # H.264 wants even sizes; pad by repeating the edge.
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    data = iio.imwrite("<bytes>", frames, extension=".mp4", fps=fps, codec="libx264",
                       macro_block_size=1)
    atomic_write_bytes(path, data)


class TerminalOutput:
    """A compact line per log call: env steps, env steps/s, updates, and the latest score and losses."""

    SHOWN = {"fps": "env steps/s", "train/updates": "updates", "episode/score": "score",
             "episode/length": "length", "train/model_loss_mean": "model loss"}

    def __init__(self, total_steps: int | None = None, stream=None):
        self.total = total_steps
        self.stream = stream  # None: sys.stdout when writing, also while a progress bar redirects it

    def __call__(self, step: int, scalars: Mapping[str, float]) -> None:
        parts = [f"step {step:,}" + (f"/{self.total:,}" if self.total else "")]
        for key, name in self.SHOWN.items():
            if key in scalars and math.isfinite(scalars[key]):
                value = scalars[key]
                parts.append(f"{name} {value:,.0f}" if key == "train/updates" else f"{name} {value:.4g}")
        extra = len(scalars) - sum(1 for k in self.SHOWN if k in scalars)
        if extra > 0:
            parts.append(f"(+{extra} metrics in metrics.jsonl)")
        say(" | ".join(parts), file=self.stream)  # a closed pipe does not stop the run


class JSONLOutput:
    """Appends one JSON line per call to `metrics.jsonl`."""

    def __init__(self, logdir: pathlib.Path):
        self.path = logdir / "metrics.jsonl"

    def __call__(self, step: int, scalars: Mapping[str, float]) -> None:
        record = {"step": int(step)}
        record.update({k: (v if math.isfinite(v) else None) for k, v in scalars.items()})
        append_bytes(self.path, (json.dumps(record, allow_nan=False) + "\n").encode())

    def truncate_after(self, step: int) -> int:
        """Drops records with step > `step` (after resuming from a checkpoint) and lines that are not
        records (cut by a crash, or damaged); returns how many lines were dropped."""
        if not self.path.exists():
            return 0
        data = self.path.read_bytes()
        kept, dropped = [], 0
        for line in data.splitlines():
            record = parse_record(line)
            if record is None or record["step"] > step:
                dropped += 1
            else:
                kept.append(line)
        if dropped or (data and not data.endswith(b"\n")):  # never append onto a cut line
            atomic_write_bytes(self.path, b"".join(line + b"\n" for line in kept))
        return dropped


class CSVOutput:
    """`metrics.csv`: a `step` column and one column per metric, in order of first appearance."""

    def __init__(self, logdir: pathlib.Path):
        self.path = logdir / "metrics.csv"
        self.columns: list[str] = []
        if self.path.exists():
            with open(self.path, newline="") as file:
                self.columns = next(csv.reader(file), ["step"])[1:]

    def __call__(self, step: int, scalars: Mapping[str, float]) -> None:
        new = [key for key in scalars if key not in self.columns]
        row = {"step": int(step), **{k: (v if math.isfinite(v) else "") for k, v in scalars.items()}}
        if new or not self.path.exists():  # a new column: write the file again with the wider header
            rows = self.rows()
            self.columns += new
            atomic_write_bytes(self.path, self._text(rows + [row], header=True))
        else:
            append_bytes(self.path, self._text([row], header=False))

    def rows(self) -> list[dict]:
        if not self.path.exists():
            return []
        with open(self.path, newline="") as file:
            return list(csv.DictReader(file))

    def truncate_after(self, step: int) -> None:
        """Drops the rows with step > `step` (after resuming from a checkpoint) and a last row that a crash cut
        short (without its line end: its values may be cut too, and the next row would be appended onto it)."""
        if not self.path.exists():
            return
        cut = not self.path.read_bytes().endswith(b"\n")
        rows = self.rows()[:-1] if cut else self.rows()
        kept = [row for row in rows if (row.get("step") or "").isdigit() and int(row["step"]) <= step]
        if cut or len(kept) != len(rows):
            atomic_write_bytes(self.path, self._text(kept, header=True))

    def _text(self, rows: list[dict], header: bool) -> bytes:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, ["step", *self.columns], restval="", extrasaction="ignore")
        if header:
            writer.writeheader()
        writer.writerows(rows)
        return buffer.getvalue().encode()


class WandbOutput:
    """Scalars, images and videos to Weights & Biases (`pip install 'director-rl[wandb]'`).

    The run id is kept in `logdir/wandb_id`, so a resumed training run continues the same W&B run. Unlike the
    files, W&B cannot take back what it was sent: after a crash, the steps between the checkpoint and the
    crash stay in the W&B run as the crashed attempt logged them, and W&B ignores the resumed run's records of
    those steps (its steps must rise). The W&B run starts at the first record, so a start that fails before
    it leaves no W&B run and no `wandb_id`.
    """

    def __init__(self, logdir: pathlib.Path, project: str, config: Mapping[str, Any] | None = None):
        try:
            import wandb
        except ImportError:
            from director.config import ConfigError
            raise ConfigError("logger.outputs: the wandb output needs the wandb package; "
                              "pip install 'director-rl[wandb]'") from None
        self.wandb, self.logdir, self.project, self.config = wandb, logdir, project, dict(config or {})
        self._run = None

    @property
    def run(self):
        if self._run is None:
            id_file = self.logdir / "wandb_id"
            run_id = id_file.read_text().strip() if id_file.exists() else self.wandb.util.generate_id()
            atomic_write_bytes(id_file, run_id.encode())
            self._run = self.wandb.init(project=self.project, dir=str(self.logdir), name=self.logdir.name,
                                        id=run_id, resume="allow", config=self.config)
        return self._run

    def __call__(self, step: int, scalars: Mapping[str, float]) -> None:
        self.run.log({k: v for k, v in scalars.items() if math.isfinite(v)}, step=int(step))

    def image(self, step: int, name: str, image: np.ndarray) -> None:
        self.run.log({name: self.wandb.Image(to_uint8(image))}, step=int(step))

    def video(self, step: int, name: str, path: pathlib.Path, fps: int) -> None:
        self.run.log({name: self.wandb.Video(str(path), fps=fps, format="mp4")}, step=int(step))

    def close(self) -> None:
        if self._run is not None:
            self._run.finish()


OUTPUTS = ("terminal", "jsonl", "tensorboard", "csv", "wandb")


class TensorBoardOutput:
    """TensorBoard events, in one event file per run across resumes (director/event_file.py).

    Every call ends with a flush; any OSError of a write (a full disk) is a StorageError. The event
    file is created at the first write, so an output that never writes leaves no file.
    """

    def __init__(self, logdir: pathlib.Path):
        from director.event_file import EventFile  # TensorBoard's modules load only when this output is used
        self.logdir = logdir
        self.events = EventFile(logdir)

    def __call__(self, step: int, scalars: Mapping[str, float]) -> None:
        finite = {key: value for key, value in scalars.items() if math.isfinite(value)}
        if finite:
            with self._storage():
                self.events.add_scalars(step, finite)
                self.events.flush()

    def video(self, step: int, name: str, frames: np.ndarray, fps: int = 20) -> None:
        """An animated GIF, which TensorBoard shows in its Images tab."""
        frames = to_uint8(frames)
        with self._storage():
            self.events.add_image(step, name, encode_gif(frames, fps), frames.shape[1:])
            self.events.flush()

    def image(self, step: int, name: str, image: np.ndarray) -> None:
        image = to_uint8(image)
        with self._storage():
            self.events.add_image(step, name, encode_png(image), image.shape)
            self.events.flush()

    def cut_after(self, step: int) -> None:
        """Removes the events after `step` (resuming from a checkpoint at `step`)."""
        with self._storage():
            self.events.cut_after(step)

    def flush(self) -> None:
        with self._storage():
            self.events.flush()

    close = flush

    @contextlib.contextmanager
    def _storage(self):
        try:
            yield
        except OSError as error:  # also a StorageError of append_bytes: named for the output
            raise storage_error(error, f"cannot write TensorBoard events to {self.logdir}") from error


class Logger:
    """Routes metrics to the chosen `outputs` (OUTPUTS) and video and image files.

    metrics.jsonl is always written: resuming and `director viz` read it.
    """

    def __init__(self, logdir: str | pathlib.Path, total_steps: int | None = None,
                 terminal: bool = True, tensorboard: bool = True, videos: bool = True, fps: int = 20,
                 outputs: tuple[str, ...] | None = None, wandb_project: str = "director",
                 config: Mapping[str, Any] | None = None):
        self.logdir = pathlib.Path(logdir)
        check_writable(self.logdir)  # fail before any work with a message naming the folder
        if outputs is None:
            outputs = ("jsonl",) + ("terminal",) * terminal + ("tensorboard",) * tensorboard
        unknown = sorted(set(outputs) - set(OUTPUTS))
        if unknown:
            from director.config import ConfigError
            raise ConfigError(f"logger.outputs: unknown output {', '.join(unknown)}; known: {', '.join(OUTPUTS)}")
        self.jsonl = JSONLOutput(self.logdir)
        self.terminal = TerminalOutput(total_steps) if "terminal" in outputs else None
        self.tensorboard = TensorBoardOutput(self.logdir) if "tensorboard" in outputs else None
        self.csv = CSVOutput(self.logdir) if "csv" in outputs else None
        self.wandb = WandbOutput(self.logdir, wandb_project, config) if "wandb" in outputs else None
        self.videos = videos
        self.fps = fps

    def log(self, step: int, metrics: Mapping[str, Any]) -> None:
        scalars: dict[str, float] = {}
        for key, value in metrics.items():
            scalar = to_scalar(value)
            if scalar is not None:
                scalars[key] = scalar
                continue
            array = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
            if array.ndim == 4:
                self.video(step, key, array)
            elif array.ndim == 3:
                if self.tensorboard:
                    self.tensorboard.image(step, key, array)
                if self.wandb:
                    self.wandb.image(step, key, array)
                if self.videos:  # images also land as PNG files for quick viewing
                    self.write_png(f"images/{key.replace('/', '_')}_{step:012d}.png", array)
        for output in (self.jsonl, self.tensorboard, self.csv, self.wandb, self.terminal):
            if output:
                output(step, scalars)

    def resume(self, step: int) -> int:
        """Continues a run from a checkpoint at `step`: drops the later metric records (returns how many)
        and TensorBoard events; the run's event file then continues."""
        dropped = self.jsonl.truncate_after(step)
        if self.csv:
            self.csv.truncate_after(step)
        if self.tensorboard:
            self.tensorboard.cut_after(step)
        return dropped

    def video(self, step: int, name: str, frames: np.ndarray) -> None:
        if self.tensorboard:
            self.tensorboard.video(step, name, frames, self.fps)
        if self.videos or self.wandb:
            path = self.logdir / "videos" / f"{name.replace('/', '_')}_{step:012d}.mp4"
            write_mp4(path, frames, self.fps)
            if self.wandb:
                self.wandb.video(step, name, path, self.fps)

    def write_png(self, name: str, image: np.ndarray) -> pathlib.Path:
        path = self.logdir / name
        atomic_write_bytes(path, encode_png(image))
        return path

    def flush(self) -> None:
        if self.tensorboard:
            self.tensorboard.flush()

    def sync(self) -> None:
        """Flushes, then waits until the metric files are on the disk: a checkpoint written after this never
        outlives (a power loss) the records of the steps before it."""
        self.flush()
        for path in (self.jsonl.path, self.csv and self.csv.path, self.tensorboard and self.tensorboard.events.path):
            sync_file(path)

    def close(self, quiet: bool = False) -> None:
        """Closes the event file; `quiet` drops a StorageError (while another error is reported)."""
        if self.tensorboard:
            try:
                self.tensorboard.close()
            except StorageError:
                if not quiet:
                    raise
        if self.wandb:
            self.wandb.close()


def parse_record(line: bytes) -> dict | None:
    """One metrics.jsonl line as a record, or None for a line that is not one: cut short, not
    UTF-8, not a JSON object, or without a finite numeric `step`."""
    try:
        record = json.loads(line.decode("utf-8"))
    except ValueError:  # UnicodeDecodeError and JSONDecodeError
        return None
    if not isinstance(record, dict):
        return None
    step = record.get("step")
    if isinstance(step, bool) or not isinstance(step, (int, float)) or not math.isfinite(step):
        return None
    return record


def read_metrics(path: str | pathlib.Path) -> tuple[list[dict], int]:
    """(records, number of lines skipped) of a metrics.jsonl; see `parse_record` for what is skipped."""
    records, skipped = [], 0
    for line in pathlib.Path(path).read_bytes().splitlines():
        record = parse_record(line)
        if record is None:
            skipped += line.strip() != b""
        else:
            records.append(record)
    return records, skipped


def encode_png(image: np.ndarray) -> bytes:
    import imageio.v3 as iio
    return iio.imwrite("<bytes>", to_uint8(image), extension=".png")
