"""MatterSim's discrete views rendered from Matterport skyboxes, without MatterSim (torch, CPU or CUDA).

MatterSim (Matterport3DSimulator @589d091b) draws a unit cube around the camera, textured with the
viewpoint's six skybox faces, through OpenGL. This module computes the same picture directly: for
every output pixel, the direction in which the fragment shader samples the cube map, then the cube
map's own face selection and bilinear filter. The facts it reproduces (``MatterSim.cpp``
``renderScene``, ``vertex.sh``, ``fragment.sh``, ``NavGraph.cpp``):

* **Texture.** ``{vp}_skybox_small.jpg`` holds six square faces side by side; the whole strip is
  decoded, then cut: strip face ``k`` is GL cube target ``STRIP_TO_GL_TARGET[k]`` (+Y, +Z, +X, -Z,
  -X, -Y). Texture row 0 of a face is its ``t`` = 0 edge, column 0 its ``s`` = 0 edge. MatterSim
  uploads OpenCV's BGR arrays as ``GL_BGR`` and reads back ``GL_BGR``, so there is no channel swap:
  whatever order the texture array has, the image comes out in it.
* **Filter.** ``GL_LINEAR`` min/mag, no mipmaps, ``CLAMP_TO_EDGE``; ``GL_TEXTURE_CUBE_MAP_SEAMLESS``
  is never enabled, so bilinear taps are clamped inside the selected face (no blending across a
  seam). The face is the major axis of the direction (the GL specification's table), the texel
  coordinate is ``u = s·size − ½`` (pixel centres at integers).
* **Camera.** ``perspective(vfov, W/H, 0.1, 100)`` and model-view ``M = RotX(−π/2 + elevation) ·
  RotZ(π + heading) · R · scale`` with ``R`` the upper-left 3×3 of the viewpoint's row-major
  connectivity ``pose`` (translation dropped, scale irrelevant for a direction). The fragment
  samples the cube at the model-space vertex, i.e. at ``v = Mᵀ·d`` for eye ray ``d`` (M's linear
  part is orthogonal). Output pixels are sampled at their centres.
* **Readback.** ``glReadPixels`` fills the top-down ``cv::Mat`` from the GL window's *bottom* row,
  so output row ``r`` is window row ``r`` counted from the bottom (eye-ray ``y`` increases with
  ``r``).

Why the images are nevertheless upright and not mirrored: the cube-map convention (inherited from
RenderMan) is left-handed — a viewer inside the cube sees every face with ``s`` to the right and
``t`` *down* — and MatterSim's model space is the world reflected through the origin: the model-space
look direction of heading ``h``, elevation ``e`` is ``−(sin h·cos e, cos h·cos e, sin e)``. So a cube
texel at sampling direction ``v`` shows the world direction ``w = −R·v`` (:func:`cube_to_world`).
That point reflection turns eye-ray ``+y`` (window up) into world *down*, which the bottom-up readback
cancels (output row 0, window bottom, looks up in the world), and it keeps ``+x`` (right) to the
right: for heading 0 (looking along world +y) the right edge of the image looks toward world +x,
as a z-up right-handed world wants (MatterSim: "positive heading will turn right").

Usage::

    renderer = SkyboxRenderer()                       # 640x480, 60 deg VFOV, CPU
    texture = CubeTexture.from_strip(load_skybox_strip(path))
    views = renderer.render_discrete(texture, pose)   # (36, 480, 640, 3) uint8, texture channel order

The eye-ray grid of a camera is a constant (built once); per viewpoint only the rotation changes, so
the 36 views are one batched sampling call over a face atlas with one texel of edge replication
around every face, which is exactly CLAMP_TO_EDGE. Two backends compute it (``SkyboxRenderer(...,
backend=)``): ``torch`` (elementwise passes and ``torch.nn.functional.grid_sample``; CPU or CUDA, any
texture, the reference) and ``numba`` (:mod:`.skybox_kernel`, one fused CPU pass per pixel straight
to uint8, ~6x less CPU time than torch at 640x480 on 2 cores; optional dependency, the ``render``
extra). ``auto`` takes numba on CPU when it is importable. Float textures (:meth:`SkyboxRenderer.sample`)
always go through torch.
"""
from __future__ import annotations

import importlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Iterator, Literal, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from .constants import NUM_VIEWS
from .geometry import view_angles
from .image_files import open_rgb

NUM_FACES = 6
"""Faces of a cube map."""

STRIP_TO_GL_TARGET = ("+Y", "+Z", "+X", "-Z", "-X", "-Y")
"""GL cube target of each face of the ``_skybox_small`` strip, left to right (``NavGraph.cpp``)."""

DEFAULT_WIDTH = 640
DEFAULT_HEIGHT = 480
DEFAULT_VFOV_RAD = math.radians(60.0)
"""The R2R tools' camera (``setCameraResolution(640, 480)``, ``setCameraVFOV(radians(60))``)."""

ATLAS_PAD = 1
"""Texels of edge replication around every face of the atlas: a bilinear tap never reaches further
than half a texel outside the face, so one replicated texel reproduces CLAMP_TO_EDGE exactly."""

MAX_UINT8 = 255.0

POSE_SIZE = 16
"""A connectivity ``pose`` is a row-major 4x4 matrix."""

BACKENDS = ("auto", "numba", "torch")
"""Sampling backends of :class:`SkyboxRenderer`: ``auto`` = numba on CPU when importable, else torch."""
Backend = Literal["auto", "numba", "torch"]

KERNEL_MODULE = "tagavlm_plugin.skybox_kernel"
"""The numba kernel's module, imported on first need (importing numba costs ~0.5 s)."""

VIEW_CHUNK = 12
"""Views sampled per ``grid_sample`` call: bounds the float temporaries (12 views at 640x480 are
~45 MB per float plane) without giving up the batching."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera as MatterSim sets it up: output size in pixels and vertical field of view."""

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    vfov: float = DEFAULT_VFOV_RAD
    """Vertical field of view in radians."""

    def __post_init__(self) -> None:
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not 0.0 < float(self.vfov) < math.pi:
            raise ValueError(f"camera vfov must be in (0, pi) radians, got {self.vfov}")


discrete_view_angles = view_angles
"""``(heading, elevation)`` of discrete view ``view_index`` (:func:`tagavlm_plugin.geometry.view_angles`)."""


def pose_rotation(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    """The 3x3 rotation ``R`` of a connectivity ``pose`` (16 numbers, row-major 4x4); translation dropped."""
    array = np.asarray(pose, dtype=np.float64)
    if array.size != POSE_SIZE and array.shape != (3, 3):
        raise ValueError(f"pose must be a row-major 4x4 (16 numbers) or a 3x3 rotation, got shape {array.shape}")
    return array.reshape(3, 3) if array.shape == (3, 3) else array.reshape(4, 4)[:3, :3].copy()


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def model_view(rotation: np.ndarray, heading: float, elevation: float) -> np.ndarray:
    """MatterSim's model-view rotation ``RotX(−π/2 + e) · RotZ(π + h) · R`` (3x3, float64)."""
    return _rot_x(-math.pi / 2.0 + elevation) @ _rot_z(math.pi + heading) @ rotation


def cube_to_world(directions: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """World direction shown by the cube texel at sampling direction ``v``: ``w = −R·v`` (rows of ``directions``)."""
    return -np.asarray(directions, dtype=np.float64) @ np.asarray(rotation, dtype=np.float64).T


def world_to_cube(directions: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Inverse of :func:`cube_to_world`: ``v = −Rᵀ·w``."""
    return -np.asarray(directions, dtype=np.float64) @ np.asarray(rotation, dtype=np.float64)


def look_direction(heading: float, elevation: float) -> np.ndarray:
    """World direction of a camera: heading from +y toward +x (turning right), elevation up (+z)."""
    return np.array([math.sin(heading) * math.cos(elevation), math.cos(heading) * math.cos(elevation),
                     math.sin(elevation)])


def eye_rays(camera: Camera) -> np.ndarray:
    """``(H, W, 3)`` eye-space ray of every output pixel centre (not normalised; GL looks down −z).

    Output row ``r`` is GL window row ``r`` from the bottom (``glReadPixels`` order), so ``y`` grows
    with the row index; ``x`` grows with the column.
    """
    tan_half = math.tan(float(camera.vfov) / 2.0)
    aspect = camera.width / camera.height
    ndc_x = (2.0 * (np.arange(camera.width) + 0.5) / camera.width - 1.0) * tan_half * aspect
    ndc_y = (2.0 * (np.arange(camera.height) + 0.5) / camera.height - 1.0) * tan_half
    rays = np.empty((camera.height, camera.width, 3), dtype=np.float64)
    rays[..., 0] = ndc_x[None, :]
    rays[..., 1] = ndc_y[:, None]
    rays[..., 2] = -1.0
    return rays


def _check_uint8_image(array: np.ndarray, what: str) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
        raise ValueError(f"{what} must be a (H, W, 3) uint8 array, got {array.dtype} {array.shape}")
    return array


_TEXEL_DIRECTION = {
    # GL target: direction of face coordinate (sc, tc) in [-1, 1]^2, the inverse of the GL table.
    "+X": lambda sc, tc: (np.ones_like(sc), -tc, -sc),
    "-X": lambda sc, tc: (-np.ones_like(sc), -tc, sc),
    "+Y": lambda sc, tc: (sc, np.ones_like(sc), tc),
    "-Y": lambda sc, tc: (sc, -np.ones_like(sc), -tc),
    "+Z": lambda sc, tc: (sc, -tc, np.ones_like(sc)),
    "-Z": lambda sc, tc: (-sc, -tc, -np.ones_like(sc)),
}


def cube_face_directions(face_size: int) -> np.ndarray:
    """``(6, S, S, 3)`` unit sampling direction of every texel centre, strip order, row = ``t``, column = ``s``.

    The reference's ``smooth`` strip is ``round(127.5·(1 + d))`` of exactly this; tests build direction
    fields from it to check the camera geometry without any image.
    """
    centres = (np.arange(face_size) + 0.5) / face_size * 2.0 - 1.0
    tc, sc = np.meshgrid(centres, centres, indexing="ij")
    faces = np.stack([np.stack(_TEXEL_DIRECTION[target](sc, tc), axis=-1) for target in STRIP_TO_GL_TARGET])
    return faces / np.linalg.norm(faces, axis=-1, keepdims=True)


class CubeTexture:
    """Six square cube faces of one viewpoint, and the padded forms the two sampling paths read.

    ``faces`` is ``(6, S, S, C)`` in the source dtype, strip face ``k`` first (order
    ``STRIP_TO_GL_TARGET``); channel order is whatever the source array had. Both padded forms carry
    one replicated texel around every face (``ATLAS_PAD``: edge replication is CLAMP_TO_EDGE) and are
    made on first use, so each renderer pays only for its own: :attr:`padded` ``(6, S+2, S+2, C)``
    numpy (what the numba kernel reads), :attr:`atlas` the torch path's ``(1, C, 6·(S+2), S+2)``
    float32 atlas on ``device`` (on an accelerator the faces are uploaded as they are and padded there).
    """

    def __init__(self, faces: np.ndarray, device: str | torch.device = "cpu") -> None:
        if faces.ndim != 4 or faces.shape[0] != NUM_FACES or faces.shape[1] != faces.shape[2]:
            raise ValueError(f"cube faces must be a ({NUM_FACES}, S, S, C) array, got {faces.shape}")
        self.faces = faces
        self.face_size = int(faces.shape[1])
        self._device = torch.device(device)
        self._padded: np.ndarray | None = None
        self._atlas: torch.Tensor | None = None

    @classmethod
    def from_strip(cls, strip: np.ndarray, device: str | torch.device = "cpu") -> "CubeTexture":
        """From a decoded ``_skybox_small`` strip ``(S, 6·S, 3)`` uint8 (faces side by side)."""
        strip = _check_uint8_image(strip, "skybox strip")
        size = strip.shape[0]
        if strip.shape[1] != NUM_FACES * size:
            raise ValueError(f"skybox strip must be {NUM_FACES} square faces side by side, got {strip.shape[1]}x{size}")
        faces = strip.reshape(size, NUM_FACES, size, 3).transpose(1, 0, 2, 3)  # (6, S, S, 3)
        return cls(faces, device)

    @classmethod
    def from_faces(cls, faces: Sequence[np.ndarray], device: str | torch.device = "cpu") -> "CubeTexture":
        """From six square ``(S, S, C)`` faces in strip order (``STRIP_TO_GL_TARGET``).

        uint8 faces are images; float32 faces (any ``C``) are sampled unrounded by
        :meth:`SkyboxRenderer.sample`, e.g. a field of directions for geometry checks.
        """
        if len(faces) != NUM_FACES:
            raise ValueError(f"a cube map needs {NUM_FACES} faces, got {len(faces)}")
        arrays = [np.asarray(face) for face in faces]
        for k, face in enumerate(arrays):
            if face.dtype not in (np.uint8, np.float32) or face.ndim != 3:
                raise ValueError(f"cube face {k} must be a (S, S, C) uint8 or float32 array, "
                                 f"got {face.dtype} {face.shape}")
        size = arrays[0].shape[0]
        for k, face in enumerate(arrays):
            if face.shape[:2] != (size, size):
                raise ValueError(f"cube face {k} is {face.shape[1]}x{face.shape[0]}; all faces must be {size}x{size}")
        return cls(np.stack(arrays), device)

    @property
    def device(self) -> torch.device:
        return self._device

    @property
    def channels(self) -> int:
        return int(self.faces.shape[-1])

    @property
    def dtype(self) -> np.dtype:
        return self.faces.dtype

    @property
    def padded(self) -> np.ndarray:
        """``(6, S+2, S+2, C)`` contiguous, source dtype: every face with its edge texels replicated once."""
        if self._padded is None:
            pad = ((0, 0), (ATLAS_PAD, ATLAS_PAD), (ATLAS_PAD, ATLAS_PAD), (0, 0))
            self._padded = np.pad(self.faces, pad, mode="edge")
        return self._padded

    @property
    def atlas(self) -> torch.Tensor:
        """The torch path's ``(1, C, 6·(S+2), S+2)`` float32 atlas on ``device``, made once.

        On CPU it is reordered from :attr:`padded` in the source dtype and converted; on an accelerator
        the unpadded faces are uploaded and padded there (:func:`device_atlas`, the same values), so the
        host does no per-viewpoint work beyond the copy.
        """
        if self._atlas is None:
            if self._device.type == "cpu":
                rows = np.ascontiguousarray(self.padded.transpose(3, 0, 1, 2)).reshape(
                    1, self.channels, -1, self.face_size + 2 * ATLAS_PAD)
                self._atlas = torch.from_numpy(rows).float()
            else:
                self._atlas = device_atlas(self.faces, self._device)
        return self._atlas


def device_atlas(faces: np.ndarray, device: str | torch.device) -> torch.Tensor:
    """:attr:`CubeTexture.atlas` built on ``device``: faces ``(6, S, S, C)`` uploaded, converted, edge-padded."""
    planes = torch.from_numpy(np.ascontiguousarray(faces)).to(device).permute(0, 3, 1, 2).contiguous().float()
    padded = F.pad(planes, (ATLAS_PAD,) * 4, mode="replicate")  # (6, C, S+2, S+2)
    return padded.permute(1, 0, 2, 3).reshape(1, faces.shape[-1], -1, faces.shape[1] + 2 * ATLAS_PAD).contiguous()


def sample_cube(texture: CubeTexture, directions: torch.Tensor) -> torch.Tensor:
    """Bilinear GL cube-map lookup (no seamless filtering) of ``directions`` ``(..., 3)`` → ``(..., 3)`` float.

    Values are in texel units (0..255), unrounded; :meth:`SkyboxRenderer.render` rounds them.
    """
    shape = directions.shape[:-1]
    x, y, z = (c.contiguous() for c in directions.reshape(1, -1, 1, 3).float().unbind(-1))
    grid = _atlas_grid(x, y, z, texture.face_size)  # (1, P, 1, 2)
    out = F.grid_sample(texture.atlas, grid, mode="bilinear", padding_mode="border", align_corners=False)
    channels = texture.atlas.shape[1]
    return out.reshape(channels, -1).T.reshape(*shape, channels)


def _atlas_grid(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, face_size: int) -> torch.Tensor:
    """``grid_sample`` coordinates ``(..., 2)`` in the padded atlas for sampling directions ``(x, y, z)``.

    GL's table: major axis X → ``sc = −sign(x)·z``, ``tc = −y``; Y → ``sc = x``, ``tc = sign(y)·z``;
    Z → ``sc = sign(z)·x``, ``tc = −y``; ``s = (sc/|ma| + 1)/2``. Written as quotients so no sign
    tensor is needed (``−sign(x)·z/|x| = −z/x``). Ties go to X, then Y. The planes must be contiguous
    tensors of one shape: this runs over every output pixel, and strided access costs twice the time.
    """
    ax, ay, az = x.abs(), y.abs(), z.abs()
    is_x = (ax >= ay) & (ax >= az)
    is_y = (ay >= az) & ~is_x
    ma = torch.maximum(torch.maximum(ax, ay), az)
    s_ndc = torch.where(is_x, -z, x).div_(torch.where(is_x, x, torch.where(is_y, ay, z)))  # sc / |ma|
    t_ndc = torch.where(is_y, z, -y).div_(torch.where(is_y, y, ma))  # tc / |ma|
    # Strip face index of each GL target (STRIP_TO_GL_TARGET): +Y 0, +Z 1, +X 2, -Z 3, -X 4, -Y 5.
    face = torch.where(is_x, torch.where(x >= 0, 2.0, 4.0),
                       torch.where(is_y, torch.where(y >= 0, 0.0, 5.0), torch.where(z >= 0, 1.0, 3.0)))
    padded = face_size + 2 * ATLAS_PAD
    rows = NUM_FACES * padded
    # Padded texel coordinate (centres at integers): p = (ndc + 1)·S/2 − ½ + pad; grid_sample with
    # align_corners=False wants g = (2p + 1)/size − 1, i.e. g = ndc·S/size + (S + 2·pad)/size − 1.
    grid = torch.empty((*x.shape, 2), dtype=x.dtype, device=x.device)
    grid[..., 0] = s_ndc.mul_(face_size / padded).add_((face_size + 2 * ATLAS_PAD) / padded - 1.0)
    grid[..., 1] = t_ndc.mul_(face_size / rows).add_(face.mul_(2.0 * padded / rows)).add_(
        (face_size + 2 * ATLAS_PAD) / rows - 1.0)
    return grid


_KERNEL: ModuleType | None = None
_KERNEL_ERROR: str | None = None


def numba_kernel() -> ModuleType | None:
    """The numba kernel module, imported once; ``None`` when numba is not importable (see the reason below)."""
    global _KERNEL, _KERNEL_ERROR
    if _KERNEL is None and _KERNEL_ERROR is None:
        try:
            _KERNEL = importlib.import_module(KERNEL_MODULE)
        except ImportError as exc:
            _KERNEL_ERROR = f"{type(exc).__name__}: {exc}"
    return _KERNEL


def numba_unavailable_reason() -> str | None:
    """Why the numba backend cannot be used (``None`` when it can)."""
    return None if numba_kernel() is not None else _KERNEL_ERROR


class SkyboxRenderer:
    """Perspective views of a :class:`CubeTexture` as MatterSim renders them (see the module docstring).

    The eye-ray grid is built once per renderer (camera constant); :meth:`render` takes any batch of
    headings/elevations for one viewpoint and samples them in one call per ``VIEW_CHUNK`` views (torch)
    or one fused kernel launch (numba, on ``torch.get_num_threads()`` threads). ``backend`` is
    ``"auto"`` (numba on CPU when importable, else torch), ``"numba"`` (CPU only; refused with the
    reason when numba is missing) or ``"torch"``; :attr:`backend` is the resolved one. The numba
    backend renders 3-channel uint8 textures; others (float fields, other channel counts) go through
    torch under ``auto`` and are refused under ``numba``.
    """

    def __init__(self, camera: Camera | None = None, device: str | torch.device = "cpu",
                 backend: Backend = "auto") -> None:
        self.camera = camera if camera is not None else Camera()
        self.device = torch.device(device)
        if backend not in BACKENDS:
            raise ValueError(f"renderer backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if backend == "numba" and self.device.type != "cpu":
            raise ValueError(f"the numba renderer backend runs on CPU, not on {self.device}; use backend='torch'")
        if backend == "numba" and numba_kernel() is None:
            raise ValueError(f"the numba renderer backend needs numba (pip install 'tagavlm-plugin[render]'): "
                             f"{numba_unavailable_reason()}")
        use_numba = backend == "numba" or (backend == "auto" and self.device.type == "cpu"
                                           and numba_kernel() is not None)
        self.backend: Literal["numba", "torch"] = "numba" if use_numba else "torch"
        self._strict_numba = backend == "numba"
        rays = eye_rays(self.camera)
        self._np_ray_x = np.ascontiguousarray(rays[0, :, 0], dtype=np.float32)
        self._np_ray_y = np.ascontiguousarray(rays[:, 0, 1], dtype=np.float32)
        # d = (X[col], Y[row], -1): the grid is separable, so each direction component of a view is
        # one broadcast multiply-add of two vectors (no (H*W, 3) matmul, no strided planes).
        self._ray_x = torch.from_numpy(self._np_ray_x).to(self.device).view(1, 1, -1)
        self._ray_y = torch.from_numpy(self._np_ray_y).to(self.device).view(1, -1, 1)

    def rotations(self, pose: Sequence[float] | np.ndarray, headings: Sequence[float],
                  elevations: Sequence[float]) -> torch.Tensor:
        """``(N, 3, 3)`` matrices ``Q = Mᵀ`` taking eye rays to cube sampling directions (``v = Q·d``)."""
        return torch.from_numpy(self._rotation_array(pose, headings, elevations)).to(self.device)

    @staticmethod
    def _rotation_array(pose: Sequence[float] | np.ndarray, headings: Sequence[float],
                        elevations: Sequence[float]) -> np.ndarray:
        """:meth:`rotations` as a float32 numpy array (what both backends sample with)."""
        rotation = pose_rotation(pose)
        if len(headings) != len(elevations):
            raise ValueError(f"got {len(headings)} headings but {len(elevations)} elevations")
        mats = [model_view(rotation, float(h), float(e)).T for h, e in zip(headings, elevations)]
        array = np.stack(mats).astype(np.float32) if mats else np.empty((0, 3, 3), dtype=np.float32)
        if not np.isfinite(array).all():
            raise ValueError("pose, headings and elevations must be finite numbers")
        return array

    def _sample_chunks(self, texture: CubeTexture, pose: Sequence[float] | np.ndarray, headings: Sequence[float],
                       elevations: Sequence[float]) -> Iterator[tuple[int, torch.Tensor]]:
        """``(first view, (n, H, W, C) float texel values)`` for every ``VIEW_CHUNK`` of views."""
        if texture.device != self.device:
            raise ValueError(f"texture is on {texture.device} but the renderer on {self.device}")
        q = self.rotations(pose, headings, elevations)
        cam = self.camera
        channels = texture.channels
        for start in range(0, q.shape[0], VIEW_CHUNK):
            chunk = q[start:start + VIEW_CHUNK]
            n = chunk.shape[0]
            x, y, z = (self._ray_x * chunk[:, k, 0].view(n, 1, 1) + (self._ray_y * chunk[:, k, 1].view(n, 1, 1)
                       - chunk[:, k, 2].view(n, 1, 1)) for k in range(3))  # v = Q·(X, Y, -1), (n, H, W)
            grid = _atlas_grid(x, y, z, texture.face_size).reshape(1, -1, cam.width, 2)
            sampled = F.grid_sample(texture.atlas, grid, mode="bilinear", padding_mode="border",
                                    align_corners=False)  # (1, C, n*H, W)
            yield start, sampled[0].reshape(channels, n, cam.height, cam.width).permute(1, 2, 3, 0)

    def sample(self, texture: CubeTexture, pose: Sequence[float] | np.ndarray, headings: Sequence[float],
               elevations: Sequence[float]) -> torch.Tensor:
        """``(N, H, W, C)`` float texel values before rounding (for float textures, e.g. direction fields)."""
        return torch.cat([image for _, image in self._sample_chunks(texture, pose, headings, elevations)])

    def render(self, texture: CubeTexture, pose: Sequence[float] | np.ndarray, headings: Sequence[float],
               elevations: Sequence[float]) -> torch.Tensor:
        """``(N, H, W, 3)`` uint8 views (texture channel order) at the given headings/elevations (radians).

        GL converts the filtered value to 8 bits by rounding to nearest, as done here.
        """
        kernel = self._kernel_for(texture)
        if kernel is not None:
            return self._render_numba(kernel, texture, pose, headings, elevations)
        cam = self.camera
        out = torch.empty((len(headings), cam.height, cam.width, texture.channels), dtype=torch.uint8,
                          device=self.device)
        for start, image in self._sample_chunks(texture, pose, headings, elevations):
            out[start:start + image.shape[0]] = image.round().clamp_(0.0, MAX_UINT8).to(torch.uint8)
        return out

    def _kernel_for(self, texture: CubeTexture) -> ModuleType | None:
        """The numba kernel when this renderer uses it for ``texture``, else ``None`` (torch path)."""
        kernel = numba_kernel()
        if self.backend != "numba" or kernel is None:
            return None
        fits = texture.dtype == np.uint8 and texture.channels == kernel.CHANNELS
        if not fits and self._strict_numba:
            raise ValueError(f"the numba renderer backend renders {kernel.CHANNELS}-channel uint8 textures, "
                             f"got {texture.dtype} with {texture.channels} channels; use backend='auto'")
        return kernel if fits else None

    def _render_numba(self, kernel: ModuleType, texture: CubeTexture, pose: Sequence[float] | np.ndarray,
                      headings: Sequence[float], elevations: Sequence[float]) -> torch.Tensor:
        """:meth:`render` through the fused kernel: one launch for all views, uint8 written directly."""
        if texture.device.type != "cpu":
            raise ValueError(f"texture is on {texture.device} but the numba renderer backend runs on CPU")
        q = self._rotation_array(pose, headings, elevations)
        cam = self.camera
        out = np.empty((q.shape[0], cam.height, cam.width, texture.channels), dtype=np.uint8)
        atlas = np.ascontiguousarray(texture.padded)
        kernel.render_rgb(atlas, q, self._np_ray_x, self._np_ray_y, out, torch.get_num_threads())
        return torch.from_numpy(out)

    def render_discrete(self, texture: CubeTexture, pose: Sequence[float] | np.ndarray,
                        view_indices: Sequence[int] | None = None) -> torch.Tensor:
        """Discrete views (all 36 in view-index order by default) as ``(N, H, W, 3)`` uint8."""
        indices = range(NUM_VIEWS) if view_indices is None else view_indices
        angles = [discrete_view_angles(i) for i in indices]
        return self.render(texture, pose, [a[0] for a in angles], [a[1] for a in angles])


# ---------------------------------------------------------------------------------------------
# Skybox files (Matterport download layout)
# ---------------------------------------------------------------------------------------------

SKYBOX_SUBDIR = "matterport_skybox_images"
SMALL_SUFFIX = "_skybox_small.jpg"
"""MatterSim's input: ``{vp}_skybox_small.jpg`` (six 512-px faces side by side)."""
SAMI_TEMPLATE = "{vp}_skybox{k}_sami.jpg"
"""The raw download: ``{vp}_skybox{0..5}_sami.jpg``, 1024-px faces in strip order."""
SMALL_FACE_SIZE = 512
"""``downsize_skybox.py``'s face size."""
STRIP_JPEG_QUALITY = 95
"""OpenCV's default JPEG quality (``cv2.imwrite`` without parameters), 4:2:0 chroma subsampling."""
JPEG_SUBSAMPLING_420 = 2
"""PIL's code for 4:2:0 chroma subsampling (libjpeg's default, as OpenCV writes)."""


def small_strip_path(root: str | os.PathLike, scan: str, viewpoint: str) -> Path:
    return Path(root) / scan / SKYBOX_SUBDIR / f"{viewpoint}{SMALL_SUFFIX}"


def sami_face_paths(root: str | os.PathLike, scan: str, viewpoint: str) -> list[Path]:
    folder = Path(root) / scan / SKYBOX_SUBDIR
    return [folder / SAMI_TEMPLATE.format(vp=viewpoint, k=k) for k in range(NUM_FACES)]


def _read_rgb(path: Path) -> np.ndarray:
    """A skybox file as RGB; missing or undecodable files raise errors naming them (``image_files.open_rgb``)."""
    if not path.is_file():
        raise FileNotFoundError(f"skybox image not found: {path}")
    return np.asarray(open_rgb(path))


def load_skybox_strip(path: str | os.PathLike) -> np.ndarray:
    """Decode a ``_skybox_small.jpg`` strip as ``(S, 6·S, 3)`` uint8 RGB (PIL decodes it as OpenCV does)."""
    return _read_rgb(Path(path))


def downsize_face(face: np.ndarray, size: int = SMALL_FACE_SIZE) -> np.ndarray:
    """Area-resize a square face by an integer factor ``k``, as ``cv2.resize(..., INTER_AREA)`` does.

    OpenCV averages each ``k×k`` block, rounding two ways: for ``k = 2`` (1024 → 512, the Matterport
    case) its SIMD path computes ``(sum + 2) >> 2`` (ties up); for any other ``k`` it multiplies the
    sum by the float32 ``1/k²`` and rounds half to even. Checked once against OpenCV (opencv-python
    5.1, not a dependency) for k = 1, 2, 3, 4, 8 on random faces: identical arrays; and six such
    512-px faces written by :func:`write_strip_jpeg` are byte-identical to ``cv2.imwrite``'s file.
    ``tests/plugin/test_rendering.py`` pins both rounding rules.
    """
    face = _check_uint8_image(face, "skybox face")
    side = face.shape[0]
    if face.shape[1] != side or side % size:
        raise ValueError(f"skybox face is {face.shape[1]}x{side}; expected a square whose side is a multiple of {size}")
    k = side // size
    blocks = face.reshape(size, k, size, k, 3).astype(np.uint32).sum(axis=(1, 3))
    if k == 2:
        return ((blocks + 2) >> 2).astype(np.uint8)
    return np.rint(blocks.astype(np.float32) * np.float32(1.0 / (k * k))).astype(np.uint8)


def load_sami_faces(root: str | os.PathLike, scan: str, viewpoint: str,
                    size: int = SMALL_FACE_SIZE) -> list[np.ndarray]:
    """The six ``_sami`` faces of a viewpoint, downsized to ``size`` (RGB uint8, strip order)."""
    return [downsize_face(_read_rgb(path), size) for path in sami_face_paths(root, scan, viewpoint)]


def faces_to_strip(faces: Sequence[np.ndarray]) -> np.ndarray:
    """Concatenate six faces left to right (``np.concatenate(ims, axis=1)`` of ``downsize_skybox.py``)."""
    return np.concatenate([np.asarray(face) for face in faces], axis=1)


def write_strip_jpeg(strip: np.ndarray, path: str | os.PathLike) -> None:
    """Write a strip as ``downsize_skybox.py`` does (JPEG quality 95, 4:2:0), atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    Image.fromarray(_check_uint8_image(strip, "skybox strip"), mode="RGB").save(
        tmp, format="JPEG", quality=STRIP_JPEG_QUALITY, subsampling=JPEG_SUBSAMPLING_420)
    os.replace(tmp, path)


def detect_skybox_kind(root: str | os.PathLike, scan: str, viewpoint: str) -> str:
    """``"small"`` when the viewpoint's ``_skybox_small.jpg`` exists, else ``"sami"`` when its six faces do.

    Raises ``FileNotFoundError`` naming both expected layouts otherwise.
    """
    small = small_strip_path(root, scan, viewpoint)
    if small.is_file():
        return "small"
    sami = sami_face_paths(root, scan, viewpoint)
    if all(path.is_file() for path in sami):
        return "sami"
    raise FileNotFoundError(f"no skybox for {scan}/{viewpoint}: neither {small} nor the six {sami[0].name[:-10]}"
                            f"{{0..5}}_sami.jpg in {small.parent}")


def load_cube_texture(root: str | os.PathLike, scan: str, viewpoint: str,
                      device: str | torch.device = "cpu") -> CubeTexture:
    """The viewpoint's cube map from either Matterport layout (small strip preferred), RGB channels."""
    if detect_skybox_kind(root, scan, viewpoint) == "small":
        return CubeTexture.from_strip(load_skybox_strip(small_strip_path(root, scan, viewpoint)), device)
    return CubeTexture.from_faces(load_sami_faces(root, scan, viewpoint), device)
