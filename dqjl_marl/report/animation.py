"""An animated episode (GIF) from recorded road strips, from files only.

:func:`episode_gif` reads ``frames.npz`` (uint8 ``(P, F, H, W, 3)``: one road strip of
:func:`dqjl_marl.envs.render.road_strip` per policy and recorded step) and ``episode.json``
(labels, steps, ``dt``, metrics) written by :mod:`dqjl_marl.experiments.learned`, and writes
one GIF with the policies' strips stacked, each under a caption bar (policy, time, and at its
end the EMV passing time and whether it collided). Pillow (a matplotlib dependency) is imported
inside the function.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dqjl_marl.runs import write_atomic

CAPTION_PX = 14
_BG, _FG = (255, 255, 255), (20, 20, 20)


def _caption(label: str, t: float, ended: bool, metrics: dict) -> str:
    text = f"{label}   t = {t:5.1f} s"
    if ended and metrics:
        text += (f"   EMV passed in {metrics.get('emv_passing_time', float('nan')):.1f} s"
                 + ("   COLLISION" if metrics.get("collided") else ""))
    return text


def episode_gif(episode_dir: str | Path, gif: str | Path, frame_ms: int = 120) -> Path | None:
    """Write the GIF of an ``episode/`` folder (module docstring); ``None`` when the folder
    has no recorded episode. One palette for every frame (the strips' flat colours)."""
    from PIL import Image, ImageDraw

    d = Path(episode_dir)
    if not (d / "frames.npz").is_file() or not (d / "episode.json").is_file():
        return None
    info = json.loads((d / "episode.json").read_text())
    with np.load(d / "frames.npz") as z:
        frames = z["frames"]
    n_pol, n_frames, h, w, _ = frames.shape
    pics = []
    for f, step in enumerate(info["steps"]):
        canvas = Image.new("RGB", (w, n_pol * (h + CAPTION_PX)), _BG)
        draw = ImageDraw.Draw(canvas)
        for p, label in enumerate(info["labels"]):
            top = p * (h + CAPTION_PX)
            ended = step >= info["episode_steps"][label]
            t = min(step, info["episode_steps"][label]) * info["dt"]
            draw.text((4, top + 1), _caption(label, t, ended, info["metrics"].get(label, {})),
                      fill=_FG)
            canvas.paste(Image.fromarray(frames[p, f]), (0, top + CAPTION_PX))
        pics.append(canvas)
    from dqjl_marl.envs.render import COLORS

    swatch = Image.new("RGB", (len(COLORS) + 3, 1))
    swatch.putdata([*COLORS.values(), _BG, _FG, (128, 128, 128)])
    palette = swatch.quantize(colors=len(COLORS) + 3)  # exactly the strips' colours
    pals = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in pics]
    durations = [frame_ms] * (n_frames - 1) + [frame_ms * 15]  # hold the last frame

    def save(tmp: Path) -> None:
        pals[0].save(tmp, format="GIF", save_all=True, append_images=pals[1:], loop=0,
                     duration=durations, optimize=True)

    return write_atomic(Path(gif), save)


__all__ = ["episode_gif"]
