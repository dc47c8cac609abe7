"""Procedural multi-view-stereo training scenes, ray cast with numpy, written in the MVSNet training layout.

Each scene: a textured ground plane inside a textured background dome (sometimes open at the top, giving
pixels without depth), plus boxes, spheres and cylinders with procedural textures (multi-scale value
noise, stripes, checkers, colour blobs, a few texture-less surfaces), Lambertian shading under one
directional light plus ambient light. Views sit on a two-row arc looking at the scene centre, in the manner
of DTU's capture. Units: the cameras are about 3-4.5 units from the scene centre, so depths span roughly
1.5 to 10 units.

Per scene ``DIR/scene_XXXX/``:

* ``images/%08d.jpg`` (or ``.png``): 2x2 supersampled colour image;
* ``cams/%08d_cam.txt``: world-to-camera extrinsic, K, and ``depth_min depth_interval 192 depth_max``
  covering the view's visible depths with a margin;
* ``depths/%08d.pfm``: ground-truth z-depth of the ray through each pixel centre (0 where nothing is hit);
* ``pair.txt``: per view the other views, best first, scored by visible overlap and triangulation angle.

Pixel ``(i, j)`` (row, column) is the point ``u = j, v = i`` in image coordinates (the MVSNet convention:
``K`` maps camera coordinates to pixel indices). Output is deterministic for a seed: scene ``k`` of seed
``s`` depends only on ``(s, k)`` and the options.

Modules, in the order a scene is made: :mod:`.textures`, :mod:`.primitives`, :mod:`.layout` (the
scene drawn from its rng), :mod:`.render`, :mod:`.pairs`, :mod:`.write`, :mod:`.cli` (``generate`` and the
command line).

Command line: ``python -m cdsmvs.synth --out DIR --scenes N --seed S [--size 640x512] [--views 7]``;
``--tiny`` writes 128x128 scenes with 3 views (for tests).
"""

from __future__ import annotations

from .cli import generate, main
from .layout import Scene, ViewCamera
from .primitives import Box, Cylinder, Dome, GroundPlane, Primitive, Rays, Sphere
from .render import SceneRender, render_scene
from .textures import F32, TEXTURE_KINDS
from .write import NUM_DEPTH, write_scene

__all__ = [
    "F32",
    "NUM_DEPTH",
    "TEXTURE_KINDS",
    "Box",
    "Cylinder",
    "Dome",
    "GroundPlane",
    "Primitive",
    "Rays",
    "Scene",
    "SceneRender",
    "Sphere",
    "ViewCamera",
    "generate",
    "main",
    "render_scene",
    "write_scene",
]
