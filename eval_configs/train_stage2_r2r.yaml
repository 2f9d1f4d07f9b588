# tagavlm train --config eval_configs/train_stage2_r2r.yaml
# 8 GPUs: accelerate launch --config_file eval_configs/accelerate_fsdp.yaml -m harness_adapters.cli train --config eval_configs/train_stage2_r2r.yaml
#
# Stage 2 of the paper's SAP training: 5,000 optimizer steps at batch 16 on R2R train only,
# initialised from the result of stage 1 (eval_configs/train_stage1_r2r_aug.yaml).
# Samples: tagavlm build-sap --data-dir $DATA --split train --output data/sap/r2r_train
#          (84,280 samples from 14,039 instructions)
max_steps: 5000
seed: 0
model:
  init_from: runs/train_stage1_r2r_aug/final
  trainable: [projector, image_newline, llm, star]
  gradient_checkpointing: true
data:
  train: [data/sap/r2r_train]
  image_store:
    kind: views
    path: data/views
    skybox_root: data/matterport_skybox
    cache_size: 4096
  prompt:
    layout: interleaved
    action_space: global
  max_length: 16384
  num_workers: 4
optim:
  lr: 1.0e-5
  weight_decay: 0.0
  warmup_ratio: 0.03
  schedule: cosine
  max_grad_norm: 1.0
batch:
  effective_batch_size: 16
  per_device_batch_size: 2
distributed:
  strategy: auto
  mixed_precision: auto
checkpoint:
  output_dir: runs/train_stage2_r2r
  save_every_steps: 500
  keep_last: 2
  resume: auto
logging:
  log_every_steps: 10
validation:
  every_steps: 1000
  split: val_unseen
  max_episodes: 200
