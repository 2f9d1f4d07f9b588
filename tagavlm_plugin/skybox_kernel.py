"""The skybox renderer's fused CPU kernel (numba): direction, GL face, CLAMP_TO_EDGE bilinear, uint8 — one pass.

:class:`~tagavlm_plugin.skybox_renderer.SkyboxRenderer` builds the sampling coordinates in torch as
~25 full-size elementwise passes and then calls ``grid_sample``; on CPU that is memory-bound. This
kernel does the same arithmetic per output pixel in registers and writes the rounded uint8 texel
directly, parallel over (view, row) on numba's threads. It mirrors the torch path operation for
operation in float32 (same direction formula and evaluation order, same face ties — X, then Y — same
quotients, the vectorised ``grid_sample``'s weight products), so the two agree up to the last-bit
differences of the texel-coordinate chain (the torch path goes through normalised atlas coordinates);
``tests/plugin/test_rendering_fast.py`` pins the exact bound.

Importing this module imports numba (an optional dependency: the ``render`` extra); the renderer
imports it lazily and falls back to torch without it. The kernel is compiled on first use
(``cache=True``: numba stores the machine code in ``__pycache__`` beside this file when that is
writable, else in its user-wide cache, ``$NUMBA_CACHE_DIR`` or ``~/.cache/numba``, so a read-only
install never writes into the package) and reused by every later process.
"""
from __future__ import annotations

import threading

import numba
import numpy as np

CHANNELS = 3
"""The kernel renders 3-channel images (the strip's colour texels, interleaved)."""

_LAUNCH_LOCK = threading.Lock()
"""numba's ``workqueue`` threading layer (its fallback where neither TBB nor OpenMP is available; here
it picks ``omp``) aborts the process when two threads launch parallel kernels at once. The renderer is
shared by threads (the image store under the training recipe's collate threads), so launches are
serialised. GNU OpenMP is not fork-safe either: the project's process pools all use ``spawn``."""


@numba.njit(parallel=True, cache=True, error_model="numpy", nogil=True)
def _render_rgb(atlas: np.ndarray, rotations: np.ndarray, ray_x: np.ndarray, ray_y: np.ndarray,
                out: np.ndarray) -> None:  # pragma: no cover - compiled; tested through the renderer
    """Fill ``out`` ``(N, H, W, 3)`` uint8 with the views of ``atlas`` ``(6, S+2, S+2, 3)`` uint8 (padded faces).

    ``rotations`` ``(N, 3, 3)`` float32 maps eye ray ``(ray_x[col], ray_y[row], -1)`` to the cube
    sampling direction. The atlas has one replicated texel around every face, so the two bilinear taps
    of a coordinate in ``[0.5, S+0.5]`` (padded texel units) need no clamping: that is CLAMP_TO_EDGE.
    Per output row, a first loop (selects, no branches: LLVM vectorises it) computes each pixel's texel
    offset and bilinear fractions; a second gathers the four texels and blends them.
    """
    n_views, height, width, _ = out.shape
    padded = atlas.shape[1]
    size = padded - 2
    texels = atlas.reshape(-1)
    row_stride = padded * CHANNELS
    face_stride = padded * row_stride
    half = np.float32(size / 2.0)
    centre = np.float32((size + 1) / 2.0)  # s = 0 -> the face's left texel edge, plus the one-texel pad
    one = np.float32(1.0)
    zero = np.float32(0.0)
    lines = out.reshape(n_views * height, width * CHANNELS)
    texel_row = np.uint64(row_stride)
    step = np.uint64(CHANNELS)
    c1, c2 = np.uint64(1), np.uint64(2)  # channel offsets
    for job in numba.prange(n_views * height):
        view = job // height
        row = job - view * height
        ry = ray_y[row]
        qx, qy, qz = rotations[view, 0, 0], rotations[view, 1, 0], rotations[view, 2, 0]
        # v = Q·(X, Y, -1), evaluated as the torch path does: X·q0 + (Y·q1 - q2).
        base_x = ry * rotations[view, 0, 1] - rotations[view, 0, 2]
        base_y = ry * rotations[view, 1, 1] - rotations[view, 1, 2]
        base_z = ry * rotations[view, 2, 1] - rotations[view, 2, 2]
        frac_u = np.empty(width, np.float32)
        frac_v = np.empty(width, np.float32)
        offsets = np.empty(width, np.int32)
        for col in range(width):
            rx = ray_x[col]
            x = rx * qx + base_x
            y = rx * qy + base_y
            z = rx * qz + base_z
            ax, ay, az = abs(x), abs(y), abs(z)
            # GL's face table, ties to X then Y: X -> (sc, tc) = (-z/x, -y/|x|); Y -> (x/|y|, z/y); Z -> (x/z, -y/|z|).
            is_x = (ax >= ay) & (ax >= az)
            is_y = (ay >= az) & (not is_x)
            s = (-z if is_x else x) / (x if is_x else (ay if is_y else z))
            t = (z if is_y else -y) / (y if is_y else (ax if is_x else az))
            # Strip faces (STRIP_TO_GL_TARGET): +X 2, -X 4, +Y 0, -Y 5, +Z 1, -Z 3.
            face_x = np.int32(2) if x >= zero else np.int32(4)
            face_y = np.int32(0) if y >= zero else np.int32(5)
            face_z = np.int32(1) if z >= zero else np.int32(3)
            face = face_x if is_x else (face_y if is_y else face_z)
            u = s * half + centre
            v = t * half + centre
            floor_u = np.floor(u)
            floor_v = np.floor(v)
            # Integer clamps keep a non-finite direction inside the atlas (the renderer refuses those first).
            i0 = min(max(np.int32(floor_u), np.int32(0)), np.int32(size))
            j0 = min(max(np.int32(floor_v), np.int32(0)), np.int32(size))
            frac_u[col] = u - floor_u
            frac_v[col] = v - floor_v
            offsets[col] = face * face_stride + j0 * row_stride + i0 * CHANNELS
        line = lines[job]
        # Unsigned indices: numba then skips its negative-index wraparound selects (~25 % of the kernel's time).
        for col in range(width):
            w = frac_u[col]
            n = frac_v[col]
            e = one - w
            so = one - n
            nw, ne, sw, se = so * e, so * w, n * e, n * w  # the weight products of torch's grid_sample
            a = np.uint64(offsets[col])
            b = a + texel_row
            k = np.uint64(col) * step
            a1, b1 = a + step, b + step  # the east taps
            # Per channel: a convex blend of uint8 texels (no clamp needed), rounded half to even as torch does.
            line[k] = np.uint8(np.rint(np.float32(texels[a]) * nw + np.float32(texels[a1]) * ne
                                       + np.float32(texels[b]) * sw + np.float32(texels[b1]) * se))
            line[k + c1] = np.uint8(np.rint(np.float32(texels[a + c1]) * nw + np.float32(texels[a1 + c1]) * ne
                                            + np.float32(texels[b + c1]) * sw + np.float32(texels[b1 + c1]) * se))
            line[k + c2] = np.uint8(np.rint(np.float32(texels[a + c2]) * nw + np.float32(texels[a1 + c2]) * ne
                                            + np.float32(texels[b + c2]) * sw + np.float32(texels[b1 + c2]) * se))

def render_rgb(atlas: np.ndarray, rotations: np.ndarray, ray_x: np.ndarray, ray_y: np.ndarray, out: np.ndarray,
               threads: int) -> None:
    """Run the kernel on ``threads`` threads (at most numba's pool); arrays as :func:`_render_rgb` wants them."""
    with _LAUNCH_LOCK:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
        _render_rgb(atlas, rotations, ray_x, ray_y, out)
