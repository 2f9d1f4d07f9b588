# tagavlm eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b_local_actions.yaml --data-dir $DATA
# Ablation (0.5B, R2R val_unseen): local action space: stop or a neighbour of the current node (the paper's 'without GA').
# Expected trend (paper, cumulative table): +GA takes SR 38.40 -> 42.06.
# The paper trains one model per ablation; evaluate the checkpoint trained with the same variant:
# tagavlm train --config eval_configs/train_stage2_r2r.yaml --set data.prompt.action_space=local --set checkpoint.output_dir=runs/ablation_local_actions
# With the full released checkpoint instead, this measures the inference-time effect only.
agent: tagavlm
split: val_unseen
output: runs/r2r_val_unseen_tagavlm_0.5b_local_actions
batch_size: 8
max_decisions: 15
agent_options:
  checkpoint: runs/ablation_local_actions/final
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
    action_space: local
