# accelerate launch --config_file eval_configs/accelerate_zero2.yaml -m harness_adapters.cli train --config eval_configs/train_stage1_r2r_aug.yaml
# DeepSpeed ZeRO stage 2 on 8 GPUs: gradients and AdamW state sharded, parameters replicated.
# Needs `pip install deepspeed`. gradient_accumulation_steps must equal what the recipe derives:
# effective_batch_size 16 / (per_device_batch_size 2 x 8 GPUs) = 1.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
deepspeed_config:
  zero_stage: 2
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
