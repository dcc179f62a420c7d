"""Animated rollouts: GIF (imageio's pillow plugin) and MP4 (the imageio-ffmpeg package's ffmpeg binary).

Frames come from one reused `FrameRenderer` (the figure is built once; each frame only moves
the agents), and are streamed to the encoder one at a time.
"""
from __future__ import annotations

import os

import numpy as np

from decompgail_jax.errors import UserError
from decompgail_jax.viz.render import FrameRenderer, atomic_target

FORMATS = ("gif", "mp4")


def ffmpeg_exe() -> str:
  """The ffmpeg binary shipped by imageio-ffmpeg (a one-line error when it is unavailable)."""
  try:
    import imageio_ffmpeg
    return imageio_ffmpeg.get_ffmpeg_exe()
  except Exception as e:  # ImportError or RuntimeError("No ffmpeg exe could be found")
    raise UserError(f"mp4 output needs the imageio-ffmpeg package's ffmpeg binary ({e}); run bin/setup") from None


class _GifSink:
  def __init__(self, path: str, fps: float):
    import imageio.v3 as iio
    self.file = iio.imopen(path, "w", plugin="pillow", extension=".gif")
    self.duration_ms = 1000.0 / fps

  def write(self, frame: np.ndarray) -> None:
    self.file.write(frame, duration=self.duration_ms, loop=0)

  def close(self) -> None:
    self.file.close()


class _Mp4Sink:
  def __init__(self, path: str, fps: float, size: tuple[int, int]):
    import imageio_ffmpeg
    ffmpeg_exe()
    # The generator protocol of imageio_ffmpeg.write_frames: prime with send(None), send frames, close.
    self.gen = imageio_ffmpeg.write_frames(path, size, fps=fps, codec="libx264", pix_fmt_in="rgb24",
                                           pix_fmt_out="yuv420p", macro_block_size=2, quality=7,
                                           output_params=["-f", "mp4"])
    self.gen.send(None)

  def write(self, frame: np.ndarray) -> None:
    self.gen.send(np.ascontiguousarray(frame, np.uint8))

  def close(self) -> None:
    self.gen.close()


def write_frames(path: str | os.PathLike, frames, fmt: str | None = None, fps: float = 10.0) -> int:
  """Streams uint8 [H, W, 3] frames (an iterable) to `path` as GIF or MP4, atomically; returns the count."""
  path = os.fspath(path)
  fmt = (fmt or os.path.splitext(path)[1].lstrip(".")).lower()
  if fmt not in FORMATS:
    raise UserError(f"{path}: unknown animation format {fmt!r} (choose from {', '.join(FORMATS)})")
  tmp = atomic_target(path, "." + fmt)
  sink = None
  n = 0
  try:
    for frame in frames:
      frame = np.asarray(frame, np.uint8)
      if sink is None:
        sink = _GifSink(tmp, fps) if fmt == "gif" else _Mp4Sink(tmp, fps, (frame.shape[1], frame.shape[0]))
      sink.write(frame)
      n += 1
    if sink is None:
      raise UserError(f"{path}: no frames to write")
    sink.close()
    sink = None
    os.replace(tmp, path)
  finally:
    if sink is not None:
      try:
        sink.close()
      except Exception:
        pass
    if os.path.exists(tmp):
      os.remove(tmp)
  return n


def animate(renderer: FrameRenderer, path: str | os.PathLike, steps=None, fmt: str | None = None,
            fps: float = 10.0, progress=None) -> int:
  """Renders `steps` (default: every drawn step, 91 for a full rollout) with `renderer` into `path`.

  `progress`, if given, is called once per frame (e.g. a tqdm bar's `update`). Returns the frame count.
  """
  steps = range(renderer.num_steps) if steps is None else list(steps)

  def gen():
    for t in steps:
      yield renderer.render(t)
      if progress is not None:
        progress(1)

  return write_frames(path, gen(), fmt=fmt, fps=fps)
