"""The synthetic house world: real formats, valid graphs and paths, deterministic grounded images,
and the same harness checks as real connectivity (candidate invariants, shortest agent SR 100)."""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from PIL import Image

from harness_adapters.builtin.connectivity import Connectivity
from harness_adapters.builtin.evaluate import EvalConfig, run_evaluation
from harness_adapters.synthetic import (
    SPLITS,
    RenderConfig,
    WorldConfig,
    build_house,
    ensure_world,
    export_hdf5_views,
    generate_world,
    house_records,
    load_world,
)
from harness_adapters.synthetic.layout import COLOURS, ROOM_STYLES
from harness_adapters.synthetic.render import CEILING_RGB, build_scene, render_skybox, render_views
from tagavlm_plugin.config_utils import ConfigError, from_dict
from tagavlm_plugin.constants import HORIZON_ROW, NUM_VIEWS, VIEW_STEP_RAD, VIEWS_PER_ROW
from tagavlm_plugin.image_stores import (
    SKYBOX_SUBDIR,
    SKYBOX_SUFFIX,
    HDF5ViewStore,
    ViewFolderStore,
    open_image_store,
)
from tests.adapters.test_builtin_candidates import _check_invariants

SMALL = WorldConfig(
    seed=7, seen_houses=2, unseen_houses=1, train_paths_per_house=5, val_paths_per_house=2,
    render=RenderConfig(view_width=32, view_height=24, skybox_face=24),
)
UP_ROW = HORIZON_ROW + 1


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return generate_world(tmp_path_factory.mktemp("world"), SMALL)


def _annotations(root: Path, split: str) -> list[dict]:
    return json.loads((root / "r2r" / f"R2R_{split}.json").read_text())


def _tree_hash(root: Path, patterns: tuple[str, ...]) -> str:
    digest = hashlib.sha256()
    for pattern in patterns:
        for path in sorted(root.glob(pattern)):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def test_files_are_in_the_real_formats(world):
    root = world.root
    scans = (root / "connectivity" / "scans.txt").read_text().split()
    assert scans == list(world.scans["train"]) + list(world.scans["val_unseen"])
    for scan in scans:
        entries = json.loads((root / "connectivity" / f"{scan}_connectivity.json").read_text())
        n = len(entries)
        for e in entries:
            assert set(e) == {"image_id", "pose", "included", "visible", "unobstructed", "height"}
            assert len(e["image_id"]) == 32 and int(e["image_id"], 16) >= 0
            assert len(e["pose"]) == 16 and e["pose"][15] == 1.0
            assert len(e["unobstructed"]) == n and len(e["visible"]) == n
        unob = np.array([e["unobstructed"] for e in entries])
        assert np.array_equal(unob, unob.T) and not unob.diagonal().any()
        assert not all(e["included"] for e in entries), "each house has an excluded sweep"
    for split in SPLITS:
        for item in _annotations(root, split):
            assert set(item) == {"distance", "scan", "path_id", "path", "heading", "instructions"}
            assert len(item["instructions"]) == 3 and all(isinstance(t, str) and t for t in item["instructions"])
            assert 0.0 <= item["heading"] < 2 * math.pi


def test_graphs_connected_and_excluded_sweeps_left_out(world):
    conn = Connectivity(world.root)
    for scan in conn.scans:
        graph = conn.graph(scan)
        assert nx.is_connected(graph.graph), scan
        entries = json.loads((world.root / "connectivity" / f"{scan}_connectivity.json").read_text())
        excluded = {e["image_id"] for e in entries if not e["included"]}
        assert excluded and not excluded & set(graph.graph.nodes)
        # dead ends exist somewhere (rooms with one door, corner viewpoints)
    degrees = [d for scan in conn.scans for _, d in conn.graph(scan).graph.degree()]
    assert min(degrees) == 1


def test_diagonal_edges_only_when_asked_for():
    """Inside a room, edges join grid neighbours along x or y; ``diagonal_edges`` adds the diagonal
    ones. Door edges (between rooms) may run at any angle either way."""
    import dataclasses

    def within_room_angles(cfg: WorldConfig) -> list[float]:
        angles = []
        for index in range(6):
            house, _ = build_house(cfg, index)
            vps = {vp.index: vp for vp in house.viewpoints}
            for a, b in house.edges:
                pa, pb = vps[a], vps[b]
                if pa.room == pb.room and pa.included and pb.included:
                    dx, dy = abs(pa.x - pb.x), abs(pa.y - pb.y)
                    angles.append(math.degrees(math.atan2(min(dx, dy), max(dx, dy))))
        return angles

    straight = within_room_angles(SMALL)
    assert not SMALL.diagonal_edges and straight and max(straight) < 25.0  # jitter only
    diagonal = within_room_angles(dataclasses.replace(SMALL, diagonal_edges=True))
    assert max(diagonal) > 35.0 and len(diagonal) > len(straight)


def test_paths_are_unique_shortest_walks_and_splits_are_right(world):
    conn = Connectivity(world.root)
    seen, unseen = set(world.scans["train"]), set(world.scans["val_unseen"])
    assert set(world.scans["val_seen"]) == seen and not seen & unseen
    ends = {split: {(i["scan"], i["path"][0], i["path"][-1]) for i in _annotations(world.root, split)}
            for split in SPLITS}
    assert not ends["train"] & ends["val_seen"], "val_seen reuses houses, not paths"
    path_ids = []
    for split, scans in (("train", seen), ("val_seen", seen), ("val_unseen", unseen)):
        items = _annotations(world.root, split)
        assert {i["scan"] for i in items} == scans
        per_house = SMALL.train_paths_per_house if split == "train" else SMALL.val_paths_per_house
        assert len(items) == len(scans) * per_house
        for item in items:
            graph = conn.graph(item["scan"])
            path = item["path"]
            assert SMALL.path_nodes[0] <= len(path) <= SMALL.path_nodes[1]
            assert all(graph.is_edge(a, b) for a, b in zip(path[:-1], path[1:]))
            assert graph.shortest_paths[path[0]][path[-1]] == path
            assert item["distance"] == pytest.approx(graph.distance(path[0], path[-1]), abs=1e-3)
            path_ids.append(item["path_id"])
    assert len(path_ids) == len(set(path_ids))


def test_instructions_are_grounded_and_varied(world):
    records = house_records(world.root)
    texts = []
    for split in SPLITS:
        for item in _annotations(world.root, split):
            house = records[item["scan"]]
            vps = {v["image_id"]: v for v in house["viewpoints"]}
            goal = vps[item["path"][-1]]
            goal_room = house["rooms"][goal["room"]]["kind"]
            in_room = [lm for lm in house["landmarks"] if lm["room"] == goal["room"]]
            nearest = min(in_room, key=lambda lm: math.hypot(lm["x"] - goal["x"], lm["y"] - goal["y"]),
                          default={"name": goal_room})["name"]
            start_room = house["rooms"][vps[item["path"][0]]["room"]]["kind"]
            for text in item["instructions"]:
                lower = text.lower()
                assert goal_room in lower or nearest in lower, (text, goal_room, nearest)
                assert start_room in lower, (text, start_room)
                texts.append(text)
    assert len(set(texts)) >= 0.9 * len(texts)


def test_world_is_deterministic_for_a_seed(world, tmp_path):
    again = generate_world(tmp_path / "again", SMALL, workers=2)  # same bytes from worker processes
    patterns = ("connectivity/*", "r2r/*", "images/**/*.png", "images/**/*.jpg")
    assert _tree_hash(world.root, patterns) == _tree_hash(again.root, patterns)
    # a fresh interpreter with another hash seed writes the same graphs and annotations
    script = ("import sys; from harness_adapters.synthetic import WorldConfig, RenderConfig, generate_world; "
              f"generate_world(sys.argv[1], {SMALL!r}, images=False)")
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    subprocess.run([sys.executable, "-c", script, str(tmp_path / "fresh")], check=True, env=env,
                   cwd=Path(__file__).resolve().parents[2])
    patterns = ("connectivity/*", "r2r/*")
    assert _tree_hash(world.root, patterns) == _tree_hash(tmp_path / "fresh", patterns)
    other = generate_world(tmp_path / "other", WorldConfig(**{**SMALL.__dict__, "seed": 8}), images=False)
    assert _tree_hash(world.root, ("r2r/*",)) != _tree_hash(other.root, ("r2r/*",))


def test_images_exist_are_not_blank_and_depend_on_direction(world):
    store = open_image_store(world.image_store_config())
    conn = Connectivity(world.root)
    r = SMALL.render
    for scan in conn.scans:
        for vp in conn.graph(scan).viewpoints:
            views = [np.asarray(store.view(scan, vp, ix), float) for ix in range(NUM_VIEWS)]
            assert all(v.shape == (r.view_height, r.view_width, 3) for v in views)
            # a view of a wall 1 m away is nearly flat (as in Matterport), but never constant
            assert all(v.std() > 1.0 for v in views), (scan, vp, "blank view")
            assert np.mean([v.std() for v in views]) > 15.0, (scan, vp, "views carry little structure")
            front, back = views[HORIZON_ROW * VIEWS_PER_ROW], views[HORIZON_ROW * VIEWS_PER_ROW + VIEWS_PER_ROW // 2]
            assert np.abs(front - back).mean() > 2.0, (scan, vp, "opposite views look the same")
            assert not np.array_equal(views[HORIZON_ROW * VIEWS_PER_ROW], views[UP_ROW * VIEWS_PER_ROW])
            pano = store.panorama(scan, vp)
            assert pano.size == (4 * r.skybox_face, r.skybox_face) and np.asarray(pano, float).std() > 5.0


def test_view_toward_a_landmark_shows_its_colour(world):
    checked = unique = 0
    for index in range(SMALL.seen_houses + SMALL.unseen_houses):
        house, _ = build_house(SMALL, index)
        scene = build_scene(house)
        for vp in house.viewpoints:
            views = render_views(scene, vp, SMALL.render)  # (36, H, W, 3)
            for lm in house.landmarks_in(vp.room):
                others = [o for o in house.landmarks if o.index != lm.index]
                if any(_blocks(vp, lm, o) for o in others):
                    continue
                heading = math.atan2(lm.x - vp.x, lm.y - vp.y) % (2 * math.pi)
                col = int(math.floor(heading / VIEW_STEP_RAD + 0.5)) % VIEWS_PER_ROW
                # a low object close by is only in the view looking down, a chandelier in the one looking up
                shown = views[col::VIEWS_PER_ROW]  # (3, H, W, 3) the column's three elevations
                assert (shown == COLOURS[lm.colour]).all(-1).any(), (house.scan, vp.image_id, lm.name)
                away = views[HORIZON_ROW * VIEWS_PER_ROW + (col + VIEWS_PER_ROW // 2) % VIEWS_PER_ROW]
                if lm.colour not in {o.colour for o in others} | {d.colour for d in house.doors}:
                    assert not (away == COLOURS[lm.colour]).all(-1).any(), (house.scan, vp.image_id, lm.name)
                    unique += 1
                checked += 1
    assert checked >= 20 and unique >= 3
    assert all(c not in [w for w, _ in ROOM_STYLES.values()] for c in COLOURS.values())


def _blocks(vp, lm, other) -> bool:
    """Whether ``other``'s footprint crosses the sight line from ``vp`` to ``lm``."""
    p, q, c = np.array([vp.x, vp.y]), np.array([lm.x, lm.y]), np.array([other.x, other.y])
    t = np.clip(np.dot(c - p, q - p) / np.dot(q - p, q - p), 0.0, 1.0)
    return float(np.linalg.norm(p + t * (q - p) - c)) < other.radius + 0.05


def test_builtin_candidate_invariants_hold_on_every_viewpoint(world):
    conn = Connectivity(world.root)
    n = 0
    for s, scan in enumerate(conn.scans):
        graph = conn.graph(scan)
        for v, vp in enumerate(graph.viewpoints):
            _check_invariants(graph, vp, (s + v) % NUM_VIEWS)
            n += 1
    assert n == world.num_viewpoints - (SMALL.seen_houses + SMALL.unseen_houses) * SMALL.excluded_viewpoints_per_house


@pytest.mark.parametrize("split", SPLITS)
def test_shortest_agent_reproduces_every_path(world, tmp_path, split):
    cfg = EvalConfig(agent="shortest", split=split, data_dir=world.root, output=tmp_path / split,
                     batch_size=4, progress=False)
    metrics = run_evaluation(cfg, stream=io.StringIO()).metrics
    assert metrics["sr"] == pytest.approx(100.0)
    assert metrics["spl"] == pytest.approx(100.0)
    assert metrics["nDTW"] == pytest.approx(100.0)


def test_config_validation_and_cache(tmp_path):
    with pytest.raises(ValueError, match="rooms_per_house"):
        WorldConfig(rooms_per_house=(5, 12))
    with pytest.raises(ValueError, match="image_ext"):
        WorldConfig(image_ext="gif")
    with pytest.raises(ValueError, match="room_size_m"):
        WorldConfig(room_size_m=(2.0, 4.0))
    loaded = from_dict(WorldConfig, {"seed": 5, "grid": [2, 4], "render": {"view_width": 16}}, "world")
    assert loaded.grid == (2, 4) and loaded.render.view_width == 16
    with pytest.raises(ConfigError, match="world.render.*vfov"):
        from_dict(WorldConfig, {"render": {"vfov": 60}}, "world")
    tiny = WorldConfig(seed=3, seen_houses=1, unseen_houses=1, train_paths_per_house=2, val_paths_per_house=1,
                       render=RenderConfig(view_width=8, view_height=6, skybox_face=6))
    first = ensure_world(tmp_path / "w", tiny)
    stamp = (tmp_path / "w" / "world.json").stat().st_mtime_ns
    assert ensure_world(tmp_path / "w", tiny) == first
    assert (tmp_path / "w" / "world.json").stat().st_mtime_ns == stamp, "cached world regenerated"
    assert load_world(tmp_path / "w").fingerprint == tiny.fingerprint()
    changed = ensure_world(tmp_path / "w", WorldConfig(**{**tiny.__dict__, "seed": 4}))
    assert changed.fingerprint != first.fingerprint
    with pytest.raises(FileNotFoundError, match="no synthetic world"):
        load_world(tmp_path / "nothing")
    assert Image.open(next((tmp_path / "w" / "images").glob("*/*/0.png"))).size == (8, 6)


def test_hdf5_export_matches_the_view_folder(world, tmp_path):
    pytest.importorskip("h5py")
    path = export_hdf5_views(world.root, tmp_path / "views.hdf5")
    folder = ViewFolderStore(world.images_dir, ext=world.image_ext)
    rgb, bgr = HDF5ViewStore(path), HDF5ViewStore(path, channel_order="bgr-as-stored")
    scan = world.scans["val_unseen"][0]
    vp = Connectivity(world.root).graph(scan).viewpoints[0]
    for ix in (0, 17, 35):
        expected = np.asarray(folder.view(scan, vp, ix))
        assert np.array_equal(np.asarray(rgb.view(scan, vp, ix)), expected)
        assert np.array_equal(np.asarray(bgr.view(scan, vp, ix)), expected[..., ::-1])


def test_skybox_is_six_continuous_cube_faces(world):
    house, _ = build_house(SMALL, 0)
    scene = build_scene(house)
    S = SMALL.render.skybox_face
    for vp in house.viewpoints[:6]:
        sky = render_skybox(scene, vp, SMALL.render).astype(float)  # (S, 6·S, 3)
        assert sky.shape == (S, 6 * S, 3)
        faces = [sky[:, k * S:(k + 1) * S] for k in range(6)]
        # neighbouring side faces meet (their edge columns look 2 pixels apart), opposite ones do not;
        # median, since a room corner can sit right on a seam
        seams = [np.abs(faces[k][:, -1] - faces[k % 4 + 1][:, 0]).mean() for k in range(1, 5)]
        opposite = [np.abs(faces[k][:, 0] - faces[(k + 1) % 4 + 1][:, 0]).mean() for k in range(1, 5)]
        assert np.median(seams) < 0.35 * np.median(opposite), (vp.image_id, seams, opposite)
        # up sees mostly ceiling, down mostly floor
        ceiling = (np.abs(faces[0] - np.asarray(CEILING_RGB)) < 40).all(-1).mean()
        assert ceiling > 0.5 and (np.abs(faces[5] - np.asarray(CEILING_RGB)) < 40).all(-1).mean() < 0.05
    stored = Image.open(next((world.images_dir / world.scans["train"][0] / SKYBOX_SUBDIR).glob(f"*{SKYBOX_SUFFIX}")))
    assert stored.size == (6 * S, S)
