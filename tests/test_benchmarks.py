"""Benchmarks that cannot rot: every ``benchmarks/*.py`` runs in its ``--quick`` mode and exits 0.

The scripts are discovered, not listed, so a new benchmark without ``--quick`` (argparse exits 2 on
the unknown flag) or one that breaks fails here. ``gpu_check.py --quick`` is its ``--cpu-smoke``:
every section (STAR kernels, agent step, recipe training, the torchrun engine step, the renderer)
at tiny sizes on CPU; its JSON must show every section finished with records. Nothing here checks a time.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = sorted((REPO_ROOT / "benchmarks").glob("*.py"))
QUICK_TIMEOUT_S = 900
"""Generous: a shared 2-core CI machine runs the gpu_check smoke (four processes) in minutes."""
KNOWN_BENCHMARKS = {
    "agent_step.py", "demo_training.py", "floyd_r2r.py", "gpu_check.py", "harness.py", "rendering.py",
    "star_attention.py",
}
GPU_CHECK_SECTIONS = {"attention", "agent", "train", "fsdp", "render"}
README_05B_DDP_GB = (9.6, 0.37, 0.25)
"""README memory table, 0.5B DDP row: weights + gradients + optimizer, saved layer inputs, MLP recompute (GB)."""

GPU_CHECK_MODULE = "benchmarks_gpu_check"

_runs: dict[str, tuple[subprocess.CompletedProcess, Path]] = {}


def _quick_run(script: Path, tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """``python SCRIPT --quick`` in a fresh folder (once per session); the process and the folder."""
    if script.name not in _runs:
        folder = tmp_path_factory.mktemp(script.stem)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
        done = subprocess.run([sys.executable, str(script), "--quick"], cwd=folder, env=env, capture_output=True,
                              text=True, timeout=QUICK_TIMEOUT_S)
        _runs[script.name] = (done, folder)
    return _runs[script.name]


def _gpu_check() -> ModuleType:
    """``benchmarks/gpu_check.py`` as a module (registered first: its dataclasses look themselves up)."""
    if GPU_CHECK_MODULE not in sys.modules:
        spec = importlib.util.spec_from_file_location(GPU_CHECK_MODULE, REPO_ROOT / "benchmarks" / "gpu_check.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[GPU_CHECK_MODULE] = module
        spec.loader.exec_module(module)
    return sys.modules[GPU_CHECK_MODULE]


def test_discovery_finds_the_known_benchmarks():
    assert KNOWN_BENCHMARKS <= {path.name for path in BENCHMARKS}


@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda path: path.name)
def test_quick_mode_exits_zero(script, tmp_path_factory):
    done, _ = _quick_run(script, tmp_path_factory)
    assert done.returncode == 0, f"{script.name} --quick exited {done.returncode}:\n{done.stdout[-3000:]}\n" \
                                 f"{done.stderr[-3000:]}"
    assert done.stdout.strip(), f"{script.name} --quick printed nothing"


def test_gpu_check_smoke_finishes_every_section_with_records(tmp_path_factory):
    done, folder = _quick_run(REPO_ROOT / "benchmarks" / "gpu_check.py", tmp_path_factory)
    assert not (folder / "gpu_check.json").exists(), "the report goes under runs/, not where it was started"
    report = json.loads((folder / "runs" / "gpu_check.json").read_text())
    sections = report["sections"]
    assert set(sections) == GPU_CHECK_SECTIONS
    for name, outcome in sections.items():
        assert outcome["status"] == "ok", f"{name}: {outcome.get('error_tail', '')[-2000:]}"
        assert outcome["records"], f"section {name} wrote no record"
    attention = [r for r in sections["attention"]["records"] if r["kind"] == "attention"]
    methods = ("plain", "star_sdpa", "star_flex", "star_eager")
    assert {(r["dtype"], r["pass"], r["method"]) for r in attention} == {
        (d, p, m) for d in ("fp32", "bf16", "fp16") for p in ("fwd", "fwd+bwd") for m in methods}
    fp32 = [r for r in attention if r["dtype"] == "fp32"]
    assert max(r["max_abs_err"] for r in fp32) < 1e-4, "fp32 STAR paths must match the fp32 reference"
    assert {r["batch"] for r in sections["agent"]["records"]} == {1, 2}
    assert all(r["decisions"] > 0 for r in sections["agent"]["records"])
    assert sections["fsdp"]["records"][0]["engine"] == "MULTI_CPU", "the engine step runs under torchrun"
    render = sections["render"]["records"]
    assert render and all(r["vs_cpu_max_diff"] == 0 and r["views"] == 36 for r in render)  # CPU vs CPU: identical
    assert "| attention |" in done.stdout and "| fsdp |" in done.stdout and "| render |" in done.stdout
    assert "target: render" in done.stdout


def test_gpu_check_render_section_compares_with_mattersim_at_full_size(tmp_path):
    """The render section's comparison with MatterSim's images (640 x 480 only), run on CPU: the pose is read
    from the reference's meta.json and the colours are compared in the same order, so it must pass here."""
    gpu_check = _gpu_check()
    data_dir = Path(os.environ.get("TAGAVLM_DATA_DIR", REPO_ROOT.parent / "shared" / "data"))
    if not (data_dir / gpu_check.RENDER_REF / "meta.json").is_file():
        pytest.skip(f"no MatterSim render reference under {data_dir} (set TAGAVLM_DATA_DIR)")
    scale = dataclasses.replace(gpu_check.SMOKE, render_size=(640, 480), render_pipeline=1)
    records = tmp_path / "render.jsonl"
    gpu_check.section_render(scale, gpu_check._Recorder(records), {"scratch": str(tmp_path)})
    rows = [json.loads(line) for line in records.read_text().splitlines()]
    assert [r["strip"] for r in rows] == ["checker", "smooth"]
    for r in rows:
        assert r["vs_cpu_max_diff"] == 0
        assert r["mattersim_min_fraction_within_2"] >= 0.999 and r["mattersim_max_mae"] <= 0.1, r
    report = {"sections": {"render": {"status": "ok", "records": rows}}}
    assert any(line.startswith("render checker on cpu") for line in gpu_check.verdicts(report))


def test_sdpa_backend_is_read_from_the_kernel_that_ran():
    from torch.nn.attention import SDPBackend, sdpa_kernel

    gpu_check = _gpu_check()
    q = k = v = torch.randn(1, 2, 16, 8)
    fused = gpu_check._sdpa_backend_of(lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v))
    with sdpa_kernel([SDPBackend.MATH]):
        math = gpu_check._sdpa_backend_of(lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v))
    assert fused == "flash (cpu)" and math == "math"
    assert gpu_check._sdpa_backend_of(lambda: q @ k.transpose(-1, -2)) == "no sdpa"


def test_node_blocks_are_82_tokens_where_they_fit_and_shrink_where_not():
    gpu_check = _gpu_check()
    for length, nodes, per_node in ((4096, 43, 76), (4096, 20, 82), (1024, 8, 82), (1024, 43, 19)):
        node_index, got = gpu_check._node_layout(length, nodes, torch.device("cpu"))
        assert got == per_node
        counts = torch.bincount(node_index[0][node_index[0] >= 0], minlength=nodes)
        assert counts.tolist() == [per_node] * nodes, (length, nodes)


def test_computed_memory_is_the_readme_formula_for_the_real_05b_shapes():
    """The training rows compare the measured peak with this figure; at the README's case (2 samples of
    L = 4,300, SigLIP frozen) it must equal the README table's 0.5B row."""
    from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
    from tagavlm_plugin.presets import tiny_config
    from tagavlm_plugin.training.config import DEFAULT_TRAINABLE
    from tagavlm_plugin.training.recipe import apply_trainable

    gpu_check = _gpu_check()
    config = tiny_config(vision=gpu_check.SIGLIP_SO400M, text=gpu_check.QWEN2_05B, image_token_id=0)
    with torch.device("meta"):
        model = TagaVLMForConditionalGeneration(config)
    apply_trainable(model, DEFAULT_TRAINABLE)
    computed_gb = gpu_check._computed_memory_mib(model, batch=2, length=4300) * gpu_check.MIB / 1e9
    assert computed_gb == pytest.approx(sum(README_05B_DDP_GB), rel=0.02)


def test_star_target_is_missed_on_the_math_kernel_or_above_the_ratio():
    gpu_check = _gpu_check()

    def cell(method: str, nodes: int, ms: float, backend: str) -> dict:
        return {"kind": "attention", "layout": "qwen2-0.5b", "nodes": nodes, "length": 4096, "dtype": "bf16",
                "pass": "fwd", "method": method, "ms": ms, "backend": backend}

    records = [cell("plain", 8, 1.0, "flash"), cell("star_sdpa", 8, 1.2, "flash"),
               cell("plain", 20, 1.0, "flash"), cell("star_sdpa", 20, 1.2, "math"),
               cell("plain", 43, 1.0, "flash"), cell("star_sdpa", 43, 1.5, "efficient")]
    report = {"machine": {"scale": "full", "device": "test", "torch": torch.__version__},
              "sections": {"attention": {"status": "ok", "seconds": 1.0, "records": records},
                           "agent": {"status": "timeout", "seconds": 90.0, "records": [], "error_tail": "killed\n"}}}
    lines = gpu_check.verdicts(report)
    assert [line.endswith("met)") for line in lines] == [True, False, False], lines
    rows = gpu_check.table_rows(report)
    assert len(rows) == len(records) + 1 and rows[-1][:2] == ["agent", "section timeout after 90 s"]
