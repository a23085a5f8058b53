"""The offscreen pictures of the Go1 on a map, shared by evaluate.py's Figure 5 and play.py's
videos: one scene (`scene`: a gradient sky, a checkered ground lit by a low sun, fog towards the
horizon; the strip of the map a route crosses when given its points), one way to draw a frame
(`draw`), and `render_frames`, which renders in a child process (MuJoCo picks its OpenGL backend
once, when it is imported, and a missing one can abort the process). For the videos also: policy
steps at a video's frame rate (`frame_qpos`), a text box on a frame (`overlay`) and the MP4 and
GIF writers. Visual only: nothing is simulated in these models, and the physics models of the
rollouts are not touched.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Optional

import mujoco
import numpy as np

import go1_env
import terrain as terrain_lib

REPO = Path(__file__).resolve().parents[1]
SKY = ([0.45, 0.64, 0.88], [0.88, 0.92, 0.97])
"""The sky's gradient, zenith to horizon (RGB); far ground fades into the horizon's."""
GROUND = ([0.74, 0.70, 0.62], [0.58, 0.54, 0.47])
"""The ground's two checker colours (RGB)."""
FOG_M = (6.0, 20.0)
"""Distances (m) from the camera where the fog starts and where it hides the ground."""


def strip(terrain: terrain_lib.Terrain, points: np.ndarray,
          margin: float) -> terrain_lib.Terrain:
    """The part of `terrain` within `margin` m of the points [n, 2] (a route): a software renderer
    draws the whole 68 x 68 m heightfield slowly."""
    s = terrain.scale
    lo = np.floor((points.min(0) - margin - np.asarray(terrain.origin)) / s).astype(int)
    hi = np.ceil((points.max(0) + margin - np.asarray(terrain.origin)) / s).astype(int) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, terrain.heights.shape)
    return dataclasses.replace(terrain, heights=terrain.heights[lo[0]:hi[0], lo[1]:hi[1]],
                               origin=tuple(np.asarray(terrain.origin) + lo * s))


def scene(terrain: terrain_lib.Terrain, points: Optional[np.ndarray] = None,
          margin: float = 4.0, draft: bool = False) -> mujoco.MjModel:
    """go1.xml on `terrain` (with points [n, 2]: on its strip within `margin` m of them), dressed
    for pictures: a gradient sky, a checkered ground lit by a low sun that casts shadows, fog
    towards the horizon. draft: a small shadow map and no multisampling, for the hundreds of
    frames of a video in a software renderer; else a 4096-pixel shadow map (Figure 5)."""
    if points is not None:
        terrain = strip(terrain, np.asarray(points), margin)
    spec = mujoco.MjSpec.from_file(str(go1_env.ASSET))
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=SKY[0], rgb2=SKY[1],
                     width=512, height=3072)
    spec.add_texture(name="ground", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=GROUND[0], rgb2=GROUND[1],
                     width=256, height=256)
    material = spec.add_material(name="ground", texrepeat=[1, 1], texuniform=True)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "ground"
    for light in spec.lights:  # the model's own overhead light would wash the slopes out
        light.diffuse = [0.25, 0.25, 0.25]
    spec.worldbody.add_light(name="low_sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             dir=[0.5, 0.8, -0.6], diffuse=[0.55, 0.53, 0.5], castshadow=True)
    terrain_lib.add_heightfield(spec, terrain)
    ground = spec.geom("terrain")
    ground.material, ground.rgba = "ground", [1.0, 1.0, 1.0, 1.0]
    model = spec.compile()
    terrain_lib.write_heights(model, terrain)
    model.vis.headlight.ambient[:] = [0.38, 0.38, 0.38]
    model.vis.headlight.diffuse[:] = [0.2, 0.2, 0.2]
    model.vis.quality.shadowsize = 1024 if draft else 4096
    if draft:
        model.vis.quality.offsamples = 0
    model.vis.rgba.fog[:] = [*SKY[1], 1.0]
    model.vis.map.fogstart, model.vis.map.fogend = (d / model.stat.extent for d in FOG_M)
    return model


def camera(distance: float, azimuth: float, elevation: float) -> mujoco.MjvCamera:
    """A free camera at that distance (m) and angles (degrees) from the point it looks at."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    return cam


def pose(model: mujoco.MjModel, data: mujoco.MjData, qpos) -> None:
    """The robot at qpos in `data`: its bodies and the scene's lights placed (mj_kinematics and
    mj_camlight: all a frame needs, no dynamics)."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)


def draw(renderer: mujoco.Renderer, data: mujoco.MjData, cam: mujoco.MjvCamera,
         lookat) -> np.ndarray:
    """One RGB frame [height, width, 3] of `data` (posed: `pose`), the camera looking at
    `lookat`, with the scene's fog."""
    cam.lookat[:] = lookat
    renderer.update_scene(data, cam)
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_FOG] = True
    return renderer.render()


def frame_qpos(qpos: np.ndarray, dt: float, fps: int, seconds: float) -> np.ndarray:
    """qpos [T + 1, ...] every dt seconds -> [frames, ...] at fps, linearly interpolated (the
    quaternion normalised), so that 50 Hz policy steps make an even 30 fps video."""
    t = np.arange(int(round(seconds * fps))) / fps / dt
    k = np.minimum(np.floor(t).astype(int), len(qpos) - 2)
    w = np.clip(t - k, 0.0, 1.0).reshape((-1,) + (1,) * (qpos.ndim - 1))
    out = (1 - w) * qpos[k] + w * qpos[k + 1]
    out[..., 3:7] /= np.linalg.norm(out[..., 3:7], axis=-1, keepdims=True)
    return out


def overlay(image: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]], font) -> np.ndarray:
    """Text lines (text, colour; a PIL font) in a translucent box at the top left of an RGB
    frame, in place."""
    from PIL import Image, ImageDraw

    pad, step = font.size // 2, int(font.size * 1.3)
    width = int(max(font.getlength(text) for text, _ in lines)) + 2 * pad
    height = 2 * pad + step * len(lines)
    box = image[:height, :width]
    box[:] = (box * 0.45).astype(np.uint8)  # darken behind the text
    img = Image.fromarray(box)
    draw = ImageDraw.Draw(img)
    for i, (text, colour) in enumerate(lines):
        draw.text((pad, pad + i * step), text, font=font, fill=colour)
    box[:] = np.asarray(img)
    return image


def write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    """An H.264 MP4 of frames [n, height, width, 3] uint8 (imageio-ffmpeg)."""
    import imageio.v2 as imageio

    with warnings.catch_warnings():  # imageio starts ffmpeg by fork + exec, not a bare fork
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7,
                                pixelformat="yuv420p", macro_block_size=8) as writer:
            for frame in frames:
                writer.append_data(frame)


def write_gif(path: Path, frames: np.ndarray, fps: int, start: float, seconds: float,
              gif_fps: int, width: int) -> None:
    """A short, small GIF (the README's) from a video's frames at fps: `seconds` from `start`
    (s), gif_fps frames per second, `width` pixels wide (the height follows)."""
    import imageio.v2 as imageio
    from PIL import Image

    first = int(round(start * fps))
    last = min(first + int(round(seconds * fps)), len(frames))
    size = (width, int(round(width * frames.shape[1] / frames.shape[2])))
    small = [np.asarray(Image.fromarray(frames[int(i)]).resize(size, Image.LANCZOS))
             for i in np.arange(first, last, fps / gif_fps)]
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, small, duration=1000 / gif_fps, loop=0)


def render_frames(terrain: terrain_lib.Terrain, qpos_list, size=(300, 400)) -> Optional[list]:
    """Offscreen frames [height, width, 3] (size) of the robot at each qpos on `terrain` (the
    whole map), seen from its left, a little ahead and above, or None when no OpenGL context can
    be made.

    The frames are rendered in a child process (`render_worker`): MUJOCO_GL if set, else OSMesa,
    then EGL."""
    backends = [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["osmesa", "egl"]
    with tempfile.TemporaryDirectory() as tmp:
        mujoco.mj_saveModel(scene(terrain), os.path.join(tmp, "model.mjb"), None)
        np.save(os.path.join(tmp, "qpos.npy"), np.asarray(qpos_list))
        for backend in backends:
            env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
            env["MUJOCO_GL"] = backend
            code = (f"import sys; sys.path.insert(0, {str(REPO)!r}); "
                    f"from dual_layer.render import render_worker; "
                    f"render_worker({tmp!r}, {size[0]}, {size[1]})")
            run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                                 timeout=300)
            frames = os.path.join(tmp, "frames.npy")
            if run.returncode == 0 and os.path.isfile(frames):
                return list(np.load(frames))
    return None


def render_worker(folder: str, height: int, width: int) -> None:
    """Child process of render_frames: model.mjb + qpos.npy in `folder` -> frames.npy."""
    model = mujoco.MjModel.from_binary_path(os.path.join(folder, "model.mjb"))
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height, width)
    # from the robot's left, a little ahead and above: the ground it is about to cross shows
    cam = camera(2.4, 125.0, -22.0)
    frames = []
    for q in np.load(os.path.join(folder, "qpos.npy")):
        pose(model, data, q)
        frames.append(draw(renderer, data, cam, [q[0] + 0.3, q[1], q[2] - 0.15]).copy())
    renderer.close()
    np.save(os.path.join(folder, "frames.npy"), np.stack(frames))
