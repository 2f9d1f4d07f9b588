"""``tagavlm train``'s progress: a bar (steps, loss, samples/s, ETA) when stderr is a terminal, and a line
per metrics record when stdout is not one (a file, ``| tee``, a scheduler's log)."""
from __future__ import annotations

import contextlib
import io
import re

import pytest

from sap_test_helpers import one_thread, train_config_dict
from tagavlm_plugin.config_utils import from_dict
from tagavlm_plugin.training.config import TrainConfig
from tagavlm_plugin.training.recipe import SapRecipe

STEPS = 2


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("stream, shown", [(_Terminal, True), (io.StringIO, False)])
def test_train_bar_on_a_terminal_only(tmp_path, sap_dir, views_dir, tokenizer_dir, stream, shown):
    cfg = from_dict(TrainConfig, train_config_dict(tmp_path / "run", sap_dir, views_dir, tokenizer_dir,
                                                   max_steps=STEPS, logging={"progress_bar": True}))
    err = stream()
    recipe = SapRecipe(cfg)
    with one_thread(), contextlib.redirect_stderr(err):
        try:
            recipe.setup()
            recipe.train()
        finally:
            recipe.cleanup()
    text = err.getvalue()
    if shown:
        assert f"{STEPS}/{STEPS}" in text and "loss=" in text and "samples_per_s=" in text
        assert re.search(r"\[\d\d:\d\d<\d\d:\d\d", text), text  # tqdm's [elapsed<ETA] field
    else:
        assert "train:" not in text and "samples_per_s" not in text


@pytest.mark.parametrize("stream, shown", [(io.StringIO, True), (_Terminal, False)])
def test_train_lines_when_stdout_is_not_a_terminal(tmp_path, sap_dir, views_dir, tokenizer_dir, stream, shown):
    cfg = from_dict(TrainConfig, train_config_dict(tmp_path / "run", sap_dir, views_dir, tokenizer_dir,
                                                   max_steps=STEPS, logging={"log_every_steps": 1}))
    out = stream()
    recipe = SapRecipe(cfg)
    with one_thread(), contextlib.redirect_stdout(out):
        try:
            recipe.setup()
            recipe.train()
        finally:
            recipe.cleanup()
    lines = [line for line in out.getvalue().splitlines() if line.startswith("train: ")]
    if not shown:
        assert lines == []
        return
    assert [line.split(" | ")[0] for line in lines] == [f"train: step {s}/{STEPS}" for s in range(1, STEPS + 1)]
    cells = r"\| loss \d+\.\d{4} \| lr \d\.\d\de[-+]\d\d \| samples/s \S+ \| \S+ steps/s \| ETA \d+:\d\d:\d\d$"
    for line in lines:
        assert re.search(cells, line), line
    assert lines[-1].endswith("ETA 0:00:00")
