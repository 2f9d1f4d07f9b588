# tagavlm eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b_images_first.yaml --data-dir $DATA
# Ablation (0.5B, R2R val_unseen): all node images before the text instead of interleaved (the paper's 'without INP').
# Expected trend (paper, cumulative table): +INP takes SR 26.14 -> 38.40.
# The paper trains one model per ablation; evaluate the checkpoint trained with the same variant:
# tagavlm train --config eval_configs/train_stage2_r2r.yaml --set data.prompt.layout=images_first --set checkpoint.output_dir=runs/ablation_images_first
# With the full released checkpoint instead, this measures the inference-time effect only.
agent: tagavlm
split: val_unseen
output: runs/r2r_val_unseen_tagavlm_0.5b_images_first
batch_size: 8
max_decisions: 15
agent_options:
  checkpoint: runs/ablation_images_first/final
  image_store:
    kind: views
    path: data/views
    skybox_root: data/matterport_skybox
    cache_size: 4096
  decode: constrained
  budget_fallback: best_scored
  device: cuda
  dtype: bfloat16
  prompt:
    layout: images_first
