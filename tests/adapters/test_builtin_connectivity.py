"""Navigation graphs (DUET's edge rule) and R2R episode loading, on the tiny world and the real data."""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from harness_adapters.builtin.connectivity import Connectivity, load_scan_graph
from harness_adapters.builtin.episodes import (
    available_splits,
    check_episodes,
    load_episodes,
    load_episodes_file,
    snap_heading,
    to_agent_episode,
)
from tests.adapters.builtin_world import GRID_SPACING_M, write_world

DEG = math.pi / 180.0


@pytest.fixture()
def world(tmp_path):
    return write_world(tmp_path)


def test_edge_rule_excludes_not_included(world):
    star = load_scan_graph(world, "star")
    assert "X" not in star and "X" not in star.graph
    assert sorted(star.neighbors("O")) == sorted("AHEGBCD")
    assert star.is_edge("A", "E") and star.is_edge("E", "A")
    assert star.graph["O"]["C"]["weight"] == pytest.approx(math.sqrt(8.0))
    assert star.positions.dtype == np.float32 and star.positions.shape == (8, 3)
    assert star.file_index["D"] == 7


def test_lazy_shortest_paths_and_distances(world):
    conn = Connectivity(world)
    assert conn._graphs == {}
    assert conn.shortest_paths["grid"]["g00"]["g11"] in (["g00", "g01", "g11"], ["g00", "g10", "g11"])
    assert conn.shortest_distances["grid"]["g00"]["g33"] == pytest.approx(6 * GRID_SPACING_M)
    assert set(conn._graphs) == {"grid"}
    assert "star" in conn.shortest_paths and len(conn.shortest_distances) == 2


def test_unknown_scan_and_missing_file(world):
    conn = Connectivity(world)
    with pytest.raises(ValueError, match="unknown scan 'nope'.*scans.txt"):
        conn.graph("nope")
    (world / "connectivity" / "scans.txt").write_text("star\ngrid\nghost\n")
    with pytest.raises(FileNotFoundError, match="ghost_connectivity.json"):
        Connectivity(world).graph("ghost")
    with pytest.raises(FileNotFoundError, match="scans.txt"):
        Connectivity(world / "elsewhere")


def test_bad_connectivity_names_the_file(world):
    path = world / "connectivity" / "star_connectivity.json"
    items = json.loads(path.read_text())
    items[2]["pose"] = items[2]["pose"][:12]
    path.write_text(json.dumps(items))
    with pytest.raises(ValueError, match="star_connectivity.json: viewpoint H has a pose of 12"):
        load_scan_graph(world, "star")


def test_episodes_one_per_instruction(world):
    conn = Connectivity(world)
    eps = load_episodes(world, "val_tiny", conn)
    assert len(eps) == 60
    assert [e["instr_id"] for e in eps[:4]] == ["0_0", "0_1", "0_2", "1_0"]
    assert eps[0]["path"][0] == eps[1]["path"][0] and eps[0]["instruction"].endswith("take 0")
    assert available_splits(world) == ["test_tiny", "val_tiny"]
    test = load_episodes(world, "test_tiny", conn)
    assert "distance" not in test[0] and len(test[0]["path"]) == 1


def test_enc_file_adds_encodings(world):
    items = json.loads((world / "r2r" / "R2R_val_tiny.json").read_text())
    for item in items:
        item["instr_encodings"] = [[101, k, 102] for k in range(3)]
    (world / "r2r" / "R2R_val_tiny_enc.json").write_text(json.dumps(items))
    eps = load_episodes(world, "val_tiny")
    assert eps[2]["instr_encoding"] == [101, 2, 102]


def test_episode_errors_name_split_and_viewpoint(world):
    with pytest.raises(ValueError, match=r"unknown split 'val_nope'.*available: test_tiny, val_tiny"):
        load_episodes(world, "val_nope")
    path = world / "r2r" / "R2R_val_tiny.json"
    items = json.loads(path.read_text())
    items[3]["path"][1] = "ghost_vp"
    path.write_text(json.dumps(items))
    with pytest.raises(ValueError, match="path_id 3: viewpoint 'ghost_vp' is not an included viewpoint of scan grid"):
        load_episodes(world, "val_tiny", Connectivity(world))
    items[3]["scan"] = "ghost_scan"
    path.write_text(json.dumps(items))
    with pytest.raises(ValueError, match="path_id 3: unknown scan 'ghost_scan'"):
        load_episodes(world, "val_tiny", Connectivity(world))
    del items[0]["heading"]
    path.write_text(json.dumps(items))
    with pytest.raises(ValueError, match="item #0 has no 'heading'"):
        load_episodes(world, "val_tiny")


def test_episodes_file_anywhere_is_the_split_reader(world, tmp_path):
    """An annotation file outside ``r2r/`` (an augmentation file) parses exactly like a split."""
    aug = tmp_path / "aug" / "my_aug.json"
    aug.parent.mkdir()
    aug.write_text((world / "r2r" / "R2R_val_tiny.json").read_text())
    conn = Connectivity(world)
    assert load_episodes_file(aug, conn) == load_episodes(world, "val_tiny", conn)
    assert len(load_episodes_file(str(aug))) == 60


def test_episodes_file_errors_name_the_file_and_entry(world, tmp_path):
    aug = tmp_path / "my_aug.json"
    items = json.loads((world / "r2r" / "R2R_val_tiny.json").read_text())
    bad = json.loads(json.dumps(items))
    bad[4]["path"][-1] = "ghost_vp"
    aug.write_text(json.dumps(bad))
    eps = load_episodes_file(aug)  # structure is fine; the graphs are checked only with connectivity
    with pytest.raises(ValueError,
                       match=rf"{re.escape(str(aug))}: path_id 4: viewpoint 'ghost_vp' is not an included viewpoint"):
        load_episodes_file(aug, Connectivity(world))
    with pytest.raises(ValueError, match=rf"{re.escape(str(aug))}: path_id 4: viewpoint 'ghost_vp'"):
        check_episodes(eps, Connectivity(world), aug)
    bad[2]["heading"] = "north"
    aug.write_text(json.dumps(bad))
    with pytest.raises(ValueError,
                       match=rf"{re.escape(str(aug))}: path_id 2: 'heading' must be a finite number, got 'north'"):
        load_episodes_file(aug)
    aug.write_text(json.dumps(items[:1] + [{"scan": "grid"}]))
    with pytest.raises(ValueError, match=rf"{re.escape(str(aug))}: item #1 has no 'path_id'"):
        load_episodes_file(aug)
    aug.write_text(json.dumps(items[:1] + [["grid"]]))
    with pytest.raises(ValueError, match=rf"{re.escape(str(aug))}: item #1 is a list, expected an object"):
        load_episodes_file(aug)
    aug.write_text(json.dumps({"paths": items}))
    with pytest.raises(ValueError, match=rf"{re.escape(str(aug))}: expected a list of paths, got dict"):
        load_episodes_file(aug)


@pytest.mark.parametrize("heading_deg, col", [(0.0, 0), (14.9, 0), (15.0, 1), (44.0, 1), (345.0, 0),
                                              (-15.0, 11), (-14.0, 0), (359.0, 0), (200.0, 7)])
def test_snap_heading_half_away_from_zero(heading_deg, col):
    heading, got = snap_heading(heading_deg * DEG)
    assert got == col and heading == pytest.approx(col * 30 * DEG)


def test_agent_episode_has_no_goal(world):
    item = load_episodes(world, "val_tiny")[0]
    ep = to_agent_episode(item)
    assert ep.start_viewpoint == item["path"][0] and ep.instr_id == "0_0"
    assert ep.heading == snap_heading(item["heading"])[0]
    assert not hasattr(ep, "path")


def test_real_data_counts(data_dir):
    conn = Connectivity(data_dir)
    assert len(load_episodes(data_dir, "val_seen", conn)) == 1021
    assert len(load_episodes(data_dir, "val_unseen", conn)) == 2349
    assert sum(len(conn.graph(s).viewpoints) for s in conn.scans) == 10567
