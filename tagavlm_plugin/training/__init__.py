"""SAP (single-step action prediction) training: sample format, dataset, collator, recipe.

* :mod:`.samples` — the on-disk sample format written by ``tagavlm build-sap`` (no torch);
* :mod:`.dataset` — samples rendered through the shared prompt builder, and the global batch plan;
* :mod:`.collator` — token ids, answer-only loss mask, node images and distances per batch;
* :mod:`.config` — the typed ``TrainConfig`` behind ``eval_configs/train_*.yaml``;
* :mod:`.recipe` — ``SapRecipe`` (setup / train / save_checkpoint / cleanup) on accelerate.

Submodules are imported on use so that reading samples never pulls in torch or transformers.
"""
