# tagavlm train --config eval_configs/train_stage1_r2r_aug.yaml
# 8 GPUs: accelerate launch --config_file eval_configs/accelerate_fsdp.yaml -m harness_adapters.cli train --config eval_configs/train_stage1_r2r_aug.yaml
#
# Stage 1 of the paper's SAP training: 12,500 optimizer steps at batch 16 on R2R train plus the
# HM3D (ScaleVLN) augmentation, from the LLaVA-OneVision base converted to our format
# (`tagavlm convert llava-onevision-qwen2-0.5b-ov checkpoints/llava-ov-0.5b-tagavlm`; STAR starts at zero).
# Samples: tagavlm build-sap --data-dir $DATA --split train \
#            --aug data/scalevln/R2R_scalevln_hm3d.json --aug-connectivity data/scalevln/connectivity \
#            --output data/sap/stage1_r2r_aug
max_steps: 12500
seed: 0
model:
  init_from: checkpoints/llava-ov-0.5b-tagavlm
  trainable: [projector, image_newline, llm, star]   # SigLIP frozen, as in the paper
  gradient_checkpointing: true
data:
  train: [data/sap/stage1_r2r_aug]
  image_store:
    kind: views                     # MapGPT's {root}/{scan}/{vp}/{view}.jpg (36 views per viewpoint)
    path: data/views
    skybox_root: data/matterport_skybox   # panoramas of visited nodes; stitched from views if left out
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
  effective_batch_size: 16        # per_device x accumulation x GPUs; accumulation derived
  per_device_batch_size: 2
distributed:
  strategy: auto                  # what the accelerate config says; DDP under plain torchrun
  mixed_precision: auto           # bf16 on GPUs that support it
checkpoint:
  output_dir: runs/train_stage1_r2r_aug
  save_every_steps: 500
  keep_last: 2
  resume: auto
logging:
  log_every_steps: 10
validation:
  every_steps: 0                  # evaluate checkpoints with `tagavlm eval`; or set e.g. 2500 (DDP / ZeRO-2)
  split: val_unseen
  max_episodes: 200
