# tagavlm eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b_no_star.yaml --data-dir $DATA
# Ablation (0.5B, R2R val_unseen): STAR-Att removed (no distance bias).
# Expected trend: in the paper's cumulative table STAR alone takes SR 17.28 -> 26.14; compare with
# r2r_val_unseen_tagavlm_0.5b.yaml. The paper trains one model per ablation; evaluate the checkpoint
# trained with the same variant. Both stages drop STAR from the model (star_enabled=false); merely
# leaving `star` out of model.trainable would keep stage 1's STAR weights, frozen, not zero:
# tagavlm train --config eval_configs/train_stage1_r2r_aug.yaml --set model.checkpoint_overrides.star_enabled=false --set "model.trainable=[projector, image_newline, llm]" --set checkpoint.output_dir=runs/ablation_no_star_stage1
# tagavlm train --config eval_configs/train_stage2_r2r.yaml --set model.init_from=runs/ablation_no_star_stage1/final --set model.checkpoint_overrides.star_enabled=false --set "model.trainable=[projector, image_newline, llm]" --set checkpoint.output_dir=runs/ablation_no_star
# With the full released checkpoint instead, this measures the inference-time effect only.
agent: tagavlm
split: val_unseen
output: runs/r2r_val_unseen_tagavlm_0.5b_no_star
batch_size: 8
max_decisions: 15
agent_options:
  checkpoint: runs/ablation_no_star/final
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
