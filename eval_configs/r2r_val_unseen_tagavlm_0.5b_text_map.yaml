# tagavlm eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b_text_map.yaml --data-dir $DATA
# Ablation (0.5B, R2R val_unseen): a MapGPT-style text map of the connectivity, and no STAR bias (the paper's text-map-instead-of-STAR row).
# Expected (paper): SR 40.70 with the text map instead of STAR, vs 42.06 with STAR.
# The paper trains one model per ablation; evaluate the checkpoint trained with the same variant
# (both stages with the text map and STAR dropped from the model, so no stage-1 STAR weights remain):
# tagavlm train --config eval_configs/train_stage1_r2r_aug.yaml --set data.prompt.text_map=true --set model.checkpoint_overrides.star_enabled=false --set "model.trainable=[projector, image_newline, llm]" --set checkpoint.output_dir=runs/ablation_text_map_stage1
# tagavlm train --config eval_configs/train_stage2_r2r.yaml --set data.prompt.text_map=true --set model.init_from=runs/ablation_text_map_stage1/final --set model.checkpoint_overrides.star_enabled=false --set "model.trainable=[projector, image_newline, llm]" --set checkpoint.output_dir=runs/ablation_text_map
# With the full released checkpoint instead, this measures the inference-time effect only.
agent: tagavlm
split: val_unseen
output: runs/r2r_val_unseen_tagavlm_0.5b_text_map
batch_size: 8
max_decisions: 15
agent_options:
  checkpoint: runs/ablation_text_map/final
  image_store:
    kind: views
    path: data/views
    skybox_root: data/matterport_skybox
    cache_size: 4096
  decode: constrained
  budget_fallback: best_scored
  device: cuda
  dtype: bfloat16
  use_star: false
  prompt:
    text_map: true
