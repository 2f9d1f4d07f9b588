"""Episode maps, metrics bar chart and the report folder: formats, backtracking marks, and PNGs
that are the right size and actually show something (not blank)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from harness_adapters.analysis.plotting import (
    COLOURS,
    DEFAULT_DPI,
    FIGURE_SIZE_IN,
    EpisodeMap,
    agent_hops,
    flatten_path,
    nested_path,
    plot_episode_map,
    plot_metrics_bars,
    plot_results,
)
from harness_adapters.analysis.report import markdown_table, table_row, write_report

pytest.importorskip("matplotlib")

# A 3x3 grid of viewpoints 2 m apart on one floor, plus one node on another floor (must be hidden).
GRID = {f"v{r}{c}": (2.0 * c, 2.0 * r, 1.5) for r in range(3) for c in range(3)}
GRID["upstairs"] = (0.0, 0.0, 5.0)
EDGES = [(f"v{r}{c}", f"v{r}{c + 1}") for r in range(3) for c in range(2)] + \
        [(f"v{r}{c}", f"v{r + 1}{c}") for r in range(2) for c in range(3)]


def _episode(**kw) -> EpisodeMap:
    base = dict(
        instr_id="7_0", scan="toy", positions=GRID, edges=EDGES,
        gt_path=["v00", "v01", "v02", "v12"],
        # decision 2 goes to v10, decision 3 backtracks through v00 to v01 (a global action)
        agent_path=[["v00"], ["v10"], ["v00", "v01"], ["v02"]],
        instruction="walk past the red sofa into the hallway and stop at the blue door " * 4,
        metrics={"NE": 2.0, "SR": 100.0},
    )
    base.update(kw)
    return EpisodeMap(**base)


def _pixels(path: Path) -> np.ndarray:
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"), dtype=np.int16)  # (H, W, 3)


def _has_colour(pixels: np.ndarray, hex_colour: str, tolerance: int = 12) -> bool:
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)], dtype=np.int16)
    return bool((np.abs(pixels - rgb).max(axis=-1) <= tolerance).any())


def assert_not_blank(path: Path, min_size: tuple[int, int]) -> np.ndarray:
    assert path.is_file() and path.stat().st_size > 1000, f"{path} missing or tiny"
    pixels = _pixels(path)
    h, w, _ = pixels.shape
    assert w >= min_size[0] and h >= min_size[1], f"{path} is {w}x{h}"
    non_white = (pixels < 245).any(axis=-1).mean()
    assert non_white > 0.02, f"{path} is almost blank ({non_white:.3%} non-white pixels)"
    return pixels


def test_nested_path_accepts_the_three_trajectory_formats():
    nested = [["a"], ["b", "c"], ["d"]]
    assert nested_path(nested) == nested
    assert nested_path(["a", "b", "c"]) == [["a"], ["b"], ["c"]]
    triples = [["a", 0.0, 0.0], ["a", 0.5, 0.0], ["b", 0.5, 0.0], ["c", 1.0, 0.0]]
    assert nested_path(triples) == [["a"], ["b"], ["c"]]
    with pytest.raises(ValueError, match="start"):
        nested_path([["a", "b"], ["c"]])
    with pytest.raises(ValueError, match="empty"):
        nested_path([])


def test_backtracking_hops_are_the_revisits():
    path = [["a"], ["b"], ["a", "c"], ["c"], ["d"]]
    assert flatten_path(path) == ["a", "b", "a", "c", "d"]
    marks = [(h.source, h.target, h.backtrack) for h in agent_hops(path)]
    assert marks == [("a", "b", False), ("b", "a", True), ("a", "c", False), ("c", "d", False)]


def test_episode_map_names_a_viewpoint_without_position():
    with pytest.raises(ValueError, match="agent_path viewpoint nowhere"):
        _episode(agent_path=[["v00"], ["nowhere"]])
    with pytest.raises(ValueError, match="gt_path is empty"):
        _episode(gt_path=[])


def test_episode_map_png_shows_graph_paths_and_backtracking(tmp_path):
    out = plot_episode_map(_episode(), tmp_path / "maps" / "ep.png")
    expected = (int(FIGURE_SIZE_IN[0] * DEFAULT_DPI), int(FIGURE_SIZE_IN[1] * DEFAULT_DPI))
    pixels = assert_not_blank(out, expected)
    assert pixels.shape[:2] == (expected[1], expected[0])
    for element in ("agent", "backtrack", "goal"):
        assert _has_colour(pixels, COLOURS[element]), f"no {element} colour in the map"


def test_episode_map_without_backtracking_has_no_red(tmp_path):
    out = plot_episode_map(_episode(agent_path=[["v00"], ["v01"], ["v02"]], metrics={}, instruction=""),
                           tmp_path / "ep.png")
    assert not _has_colour(_pixels(out), COLOURS["backtrack"], tolerance=4)


def test_metrics_bars_png(tmp_path):
    table = {"tagavlm": {"TL": 9.0, "NE": 3.1, "OSR": 60.0, "SR": 50.0, "SPL": 45.0, "nDTW": 55.0},
             "random": {"TL": 8.0, "NE": 7.5, "OSR": 20.0, "SR": 10.0, "SPL": 8.0, "nDTW": 25.0}}
    out = plot_metrics_bars(table, tmp_path / "bars.png", title="toy")
    assert_not_blank(out, (400, 300))
    with pytest.raises(ValueError, match="none of the metrics"):
        plot_metrics_bars({"a": {"foo": 1.0}}, tmp_path / "x.png")


def test_table_row_and_markdown():
    duet = {"lengths": 9.5, "nav_error": 3.25, "oracle_sr": 60.0, "sr": 50.0, "spl": 45.5, "nDTW": 55.0, "steps": 5}
    row = table_row(duet)
    assert row == {"TL": 9.5, "NE": 3.25, "OSR": 60.0, "SR": 50.0, "SPL": 45.5, "nDTW": 55.0}
    with pytest.raises(KeyError, match="'sr'"):
        table_row({k: v for k, v in duet.items() if k != "sr"}, source="run x")
    worse = {"TL": 7.0, "NE": 8.0, "OSR": 10.0, "SR": 5.0, "SPL": 4.0, "nDTW": 20.0}
    text = markdown_table({"tagavlm": row, "random": worse}, bold_best=True)
    lines = text.splitlines()
    assert lines[0].split("|")[1].strip() == "agent" and len(lines) == 4
    assert "**50.00**" in lines[2] and "**3.25**" in lines[2]  # best SR and lowest NE
    assert "**" not in lines[3]  # TL is never bold, random is worse everywhere else
    assert len({len(line) for line in markdown_table({"tagavlm": row, "random": worse}).splitlines()}) == 1


def test_write_report_folder(tmp_path):
    episode_png = plot_episode_map(_episode(), tmp_path / "report" / "episodes" / "7_0.png")
    metrics = {"tagavlm": {"lengths": 9.5, "nav_error": 3.25, "oracle_sr": 60.0, "sr": 50.0, "spl": 45.5, "nDTW": 55.0},
               "stop": {"lengths": 0.0, "nav_error": 9.0, "oracle_sr": 0.0, "sr": 0.0, "spl": 0.0, "nDTW": 10.0}}
    paths = write_report(tmp_path / "report", metrics, [(episode_png, "7_0 <ok>")], title="toy",
                         extra={"seed": 3})
    saved = json.loads(paths.metrics_json.read_text())
    assert saved["table"]["tagavlm"]["SR"] == 50.0 and saved["run"] == {"seed": 3}
    assert "| tagavlm" in paths.table_md.read_text()
    assert_not_blank(paths.bars_png, (400, 300))
    page = paths.html.read_text()
    assert 'src="episodes/7_0.png"' in page and 'src="metrics.png"' in page
    assert "7_0 &lt;ok&gt;" in page and "<b>50.00</b>" in page


def test_plot_results_on_real_r2r(data_dir, tmp_path):
    """Episode maps for a results file on real R2R val_unseen (positions from connectivity)."""
    items = json.loads((data_dir / "r2r" / "R2R_val_unseen.json").read_text())[:2]
    results = tmp_path / "results.jsonl"
    with results.open("w") as f:
        for item in items:
            gt = item["path"]
            # go one step, come back to the start (backtracking), then follow the ground truth
            trajectory = [[gt[0]], [gt[1]], [gt[0]]] + [[vp] for vp in gt[1:]]
            f.write(json.dumps({"instr_id": f"{item['path_id']}_0", "trajectory": trajectory,
                                "nav_error": 0.0, "success": 1.0}) + "\n")
    written = plot_results(results, data_dir, tmp_path / "maps", episodes=1, split="val_unseen")
    assert [p.name for p in written] == [f"{items[0]['path_id']}_0.png"]
    pixels = assert_not_blank(written[0], (600, 600))
    assert _has_colour(pixels, COLOURS["backtrack"])
