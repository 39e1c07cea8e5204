"""Record one episode at the game's full frame rate (35 frames/s: every tic, not every agent step).

The environment is stepped tic by tic (``DoomEnv(record_tics=True)``: the same game, every
``frame_skip`` tics of an action rendered), frames upscaled by ``scale`` with a caption strip (step,
action, score). Noise, when the policy sees it, is drawn on every tic too, so the video shows what the
agent faced. ``.gif`` needs only Pillow; ``.mp4`` (H.264) needs ``pip install 'ncpdoom[video]'``.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from common.agent.evaluation import Policy
from common.config import EnvConfig
from common.env.doom import DoomEnv
from common.scenarios import action_names

FPS = 35  # Doom's tic rate
CAPTION = 16  # pixels of caption strip under the frame (a multiple of 8, for H.264 blocks)


def _frame(gray: np.ndarray, scale: int, caption: str) -> np.ndarray:
    h, w = gray.shape
    img = Image.fromarray(np.ascontiguousarray(gray, dtype=np.uint8)).convert("RGB")
    img = img.resize((w * scale, h * scale), Image.Resampling.NEAREST)
    canvas = Image.new("RGB", (w * scale, h * scale + CAPTION), (0, 0, 0))
    canvas.paste(img, (0, 0))
    ImageDraw.Draw(canvas).text((4, h * scale + 2), caption, fill=(255, 255, 255))
    return np.asarray(canvas)


def gif_durations(n: int, fps: float) -> list[int]:
    """Per-frame durations in ms, multiples of 10 (GIF counts centiseconds), averaging 1000/fps."""
    ends = [round(1000.0 * (i + 1) / fps, -1) for i in range(n)]
    starts = [0.0, *ends[:-1]]
    return [max(10, int(e - s)) for s, e in zip(starts, ends)]


class VideoWriter:
    """Frames go to the file as they come: an mp4 holds none in memory (a 2,100-tic episode at scale 4
    would be some GB of RGB frames); a GIF keeps each frame as a paletted image (Pillow writes a GIF
    in one call), a quarter of RGB's size. The suffix and the mp4 encoder are checked on opening, so
    a missing encoder fails before the episode is played."""

    def __init__(self, path: str | Path, fps: float = FPS) -> None:
        self.path = Path(path)
        self.fps = fps
        self.frames = 0
        self._last: np.ndarray | None = None
        self._gif: list[Image.Image] | None = None
        self._mp4: Any = None
        suffix = self.path.suffix.lower()
        if suffix == ".gif":
            self._gif = []
        elif suffix == ".mp4":
            try:
                import imageio.v2 as imageio
            except ImportError:
                need = "mp4 needs imageio and imageio-ffmpeg: pip install 'ncpdoom[video]'"
                raise RuntimeError(need) from None
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._mp4 = imageio.get_writer(
                self.path, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=8, quality=8
            )
        else:
            raise ValueError(f"video: {path} must end in .mp4 or .gif")

    def append(self, frame: np.ndarray) -> None:
        if self._gif is None and self._mp4 is None:
            raise RuntimeError(f"video {self.path}: already closed")
        if self._gif is not None:
            self._gif.append(Image.fromarray(frame).quantize(256))
        else:
            self._mp4.append_data(frame)
        self._last = frame
        self.frames += 1

    def hold(self, count: int) -> None:
        """Repeat the last frame ``count`` times (the end of an episode stays on screen)."""
        if self._last is not None:
            for _ in range(count):
                self.append(self._last)

    def close(self) -> None:
        """Finish the file; RuntimeError if no frame came (an empty video is not written)."""
        if self._gif is None and self._mp4 is None:
            return
        if not self.frames:
            self.discard()
            raise RuntimeError(f"video {self.path}: no frames to write")
        if self._mp4 is not None:
            self._mp4.close()
            self._mp4 = None
        elif self._gif:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            first, *rest = self._gif
            durations = gif_durations(self.frames, self.fps)
            first.save(self.path, save_all=True, append_images=rest, duration=durations, loop=0)
            self._gif = None

    def discard(self) -> None:
        """Stop without a video: what the encoder wrote so far is removed (a failed recording leaves
        no file that looks finished)."""
        if self._mp4 is not None:
            with contextlib.suppress(Exception):  # the encoder may be what failed
                self._mp4.close()
            self._mp4 = None
            self.path.unlink(missing_ok=True)
        self._gif = None


def record_episode(
    env_cfg: EnvConfig, policy: Policy, path: str | Path, *, seed: int = 0, scale: int = 4
) -> dict[str, Any]:
    """Play one episode with ``policy`` and write every tic's frame to ``path``; returns its figures."""
    if scale < 1:
        raise ValueError(f"video scale must be >= 1, got {scale}")
    names = action_names(env_cfg.scenario)
    writer = VideoWriter(path)  # opened first: a wrong suffix or a missing encoder fails before playing
    rng = np.random.default_rng(seed + 1)  # the video's own noise for the tics between observations
    env: DoomEnv | None = None
    try:
        env = DoomEnv(
            env_cfg, seed=seed, record_tics=True, track_objects=bool(getattr(policy, "needs_objects", False))
        )
        info = _play(env, policy, writer, names, scale, rng)
        writer.close()
    except BaseException:  # an error, Ctrl-C or SIGTERM: no half-written video
        writer.discard()
        raise
    finally:
        if env is not None:
            env.close()
    return {
        "video": str(path),
        "frames": writer.frames,
        "fps": FPS,
        "steps": int(info["steps"]),
        "tics": int(info["tics"]),
        "score": float(info["score"]),
        "success": bool(info["success"]),
    }


def _play(
    env: DoomEnv,
    policy: Policy,
    writer: VideoWriter,
    names: tuple[str, ...],
    scale: int,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """One episode, every tic's frame to ``writer``; the last step's info."""
    obs, info = env.reset()
    policy.reset()
    first = env.raw_frame
    assert first is not None  # every reset shows a frame
    writer.append(_frame(first, scale, "step 0"))
    done = False
    while not done:
        action = policy.act(obs, info)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        caption = f"step {info['steps']}  {names[action]}  score {info['score']:+.0f}"
        for tic in env.tic_frames:
            writer.append(_frame(env.view(tic, rng), scale, caption))
    writer.hold(FPS // 2)  # the last frame stays half a second
    return info
