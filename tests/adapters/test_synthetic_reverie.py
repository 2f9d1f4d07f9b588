"""The synthetic world's REVERIE split: boxes from the ray caster, valid REVERIE files, R4R joins."""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.datasets import reverie as rv
from harness_adapters.datasets.r4r import join_paths
from harness_adapters.synthetic import RenderConfig, WorldConfig, generate_world
from harness_adapters.synthetic.layout import COLOURS
from harness_adapters.synthetic.objects import generate_reverie
from harness_adapters.synthetic.render import build_scene, view_landmark_ids
from harness_adapters.synthetic.world import SPLITS, build_house

SMALL = WorldConfig(
    seed=3, seen_houses=2, unseen_houses=1, train_paths_per_house=5, val_paths_per_house=3,
    render=RenderConfig(view_width=32, view_height=24, skybox_face=24),
)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    info = generate_world(root, SMALL)
    counts = generate_reverie(root, SMALL)
    return info, counts


def test_files_load_through_the_reverie_validators(world):
    info, counts = world
    boxes = rv.load_object_boxes(info.root / rv.REVERIE_DIRNAME / rv.BBOXES_FILE)
    connectivity = Connectivity(info.root)
    for split in SPLITS:
        episodes = rv.load_reverie_episodes(rv.split_file(info.root, split), connectivity, boxes)
        assert len(episodes) == 3 * counts[split] > 0
        for episode in episodes:
            # the goal of the ground truth sees the target: it is one of the success viewpoints
            assert episode["path"][-1] in episode["goal_viewpoints"]
            assert episode["instr_id"] == f"{episode['path_id']}_{episode['obj_id']}_{episode['instr_id'][-1]}"
    r2r_paths = sum(len(json.loads((info.root / "r2r" / f"R2R_{s}.json").read_text())) for s in SPLITS)
    assert sum(counts.values()) <= r2r_paths


def test_boxes_are_the_rendered_pixels_of_each_landmark(world):
    info, _ = world
    data = json.loads((info.root / rv.REVERIE_DIRNAME / rv.BBOXES_FILE).read_text())
    house, _ = build_house(SMALL, 0)
    scene = build_scene(house)
    checked = 0
    for vp in house.viewpoints[:8]:
        ids = view_landmark_ids(scene, vp, SMALL.render)  # (36, H, W)
        entry = data[f"{house.scan}_{vp.image_id}"]
        for obj_id, info_ in entry.items():
            landmark = house.landmarks[int(obj_id)]
            for view, (x, y, w, h) in zip(info_["visible_pos"], info_["bbox2d"]):
                image = np.asarray(Image.open(info.root / "images" / house.scan / vp.image_id / f"{view}.png"))
                mask = ids[view] == landmark.index
                # every pixel the ray caster gives the landmark has the landmark's flat colour in the image
                assert (image[mask] == np.asarray(COLOURS[landmark.colour], np.uint8)).all()
                ys, xs = np.nonzero(mask)
                scale = rv.VIEW_WIDTH / SMALL.render.view_width
                assert (x, y) == (round(xs.min() * scale), round(ys.min() * scale))
                assert (x + w, y + h) == (round((xs.max() + 1) * scale), round((ys.max() + 1) * scale))
                checked += 1
    assert checked > 0


def test_r4r_joins_the_world_paths(world):
    info, _ = world
    items = json.loads((info.root / "r2r" / "R2R_train.json").read_text())
    connectivity = Connectivity(info.root)
    joined = join_paths(items, connectivity, distance_threshold=3.0)
    assert joined
    for item in joined:
        graph = connectivity.graph(item["scan"])
        assert all(graph.is_edge(a, b) for a, b in zip(item["path"][:-1], item["path"][1:]))
        assert len(item["instructions"]) == 9


def test_boxes_are_given_only_for_included_viewpoints(world):
    # DUET's REVERIE env ends the run when a target is visible from a viewpoint off the graph
    info, _ = world
    data = json.loads((info.root / rv.REVERIE_DIRNAME / rv.BBOXES_FILE).read_text())
    connectivity = Connectivity(info.root)
    assert data
    for key in data:
        scan, vp = key.split("_")
        assert vp in connectivity.graph(scan), key
    excluded = [item["image_id"] for scan in connectivity.scans
                for item in json.loads((info.root / "connectivity" / f"{scan}_connectivity.json").read_text())
                if not item["included"]]
    assert excluded, "the synthetic world should have excluded sweeps to leave out"
