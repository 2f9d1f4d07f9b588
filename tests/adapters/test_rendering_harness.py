"""The renderer agrees with the built-in harness: a candidate's ``pointId`` view shows the candidate near its centre.

The harness (``builtin/candidates.py``) picks, for every neighbour, the discrete view whose heading and
elevation are nearest to it (DUET's sweep). Rendering a cube whose texels hold their own direction at
the viewpoint's real connectivity pose, the pixel that looks at the neighbour must lie within half a
view (15 degrees) of that view's centre, horizontally and vertically.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from harness_adapters.builtin.candidates import make_candidates
from harness_adapters.builtin.connectivity import load_scan_graph
from tagavlm_plugin.skybox_renderer import (
    Camera,
    CubeTexture,
    SkyboxRenderer,
    cube_face_directions,
    cube_to_world,
    discrete_view_angles,
)

SCANS = ("17DRP5sb8fy", "2n8kARJN3HM", "Vvot9Ly1tCj")
VIEWPOINTS_PER_SCAN = 12
HALF_VIEW_DEG = 15.0
MAX_ROW_ELEVATION_DEG = 45.0
"""Beyond +-45 degrees a neighbour is outside every row's vertical half view (stairs)."""
IN_FRAME_DEG = 1.5
"""The best pixel of a 64x48 render is within a pixel (~1.25 degrees) of the neighbour."""
CAMERA = Camera(width=64, height=48)


def _wrap_deg(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0


def test_candidate_view_shows_the_candidate_near_its_centre(data_dir: Path) -> None:
    renderer = SkyboxRenderer(CAMERA)
    texture = CubeTexture.from_faces(list(cube_face_directions(128).astype(np.float32)))
    checked = 0
    for scan in SCANS:
        graph = load_scan_graph(data_dir, scan)
        items = json.loads((data_dir / "connectivity" / f"{scan}_connectivity.json").read_text())
        poses = {item["image_id"]: item["pose"] for item in items}
        for viewpoint in graph.viewpoints[:VIEWPOINTS_PER_SCAN]:
            candidates = make_candidates(graph, viewpoint, 0)
            rotation = np.asarray(poses[viewpoint], dtype=np.float64).reshape(4, 4)[:3, :3]
            here = graph.position(viewpoint).astype(np.float64)
            for cand in candidates:
                target = np.asarray(cand["position"], dtype=np.float64) - here
                elevation_deg = math.degrees(math.atan2(target[2], math.hypot(target[0], target[1])))
                if abs(elevation_deg) > MAX_ROW_ELEVATION_DEG:
                    continue
                heading, elevation = discrete_view_angles(cand["pointId"])
                cube = renderer.sample(texture, rotation, [heading], [elevation])[0].double().numpy()
                world = cube_to_world(cube.reshape(-1, 3), rotation)
                world /= np.linalg.norm(world, axis=-1, keepdims=True)
                cos = world @ (target / np.linalg.norm(target))
                best = world[int(np.argmax(cos))]
                label = f"{scan}/{viewpoint} -> {cand['viewpointId']} (pointId {cand['pointId']})"
                assert math.degrees(math.acos(min(1.0, cos.max()))) < IN_FRAME_DEG, f"{label}: not in its view"
                best_heading = math.degrees(math.atan2(best[0], best[1]))
                best_elevation = math.degrees(math.atan2(best[2], math.hypot(best[0], best[1])))
                assert abs(_wrap_deg(best_heading - math.degrees(heading))) <= HALF_VIEW_DEG + IN_FRAME_DEG, label
                assert abs(best_elevation - math.degrees(elevation)) <= HALF_VIEW_DEG + IN_FRAME_DEG, label
                checked += 1
    assert checked > 50
