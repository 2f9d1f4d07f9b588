"""``tagavlm train``'s progress bar: steps, loss, samples/s and ETA on a terminal, nothing otherwise."""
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
