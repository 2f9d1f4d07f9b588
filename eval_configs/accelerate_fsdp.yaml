# accelerate launch --config_file eval_configs/accelerate_fsdp.yaml -m harness_adapters.cli train --config eval_configs/train_stage1_r2r_aug.yaml
# FSDP2 on 8 GPUs: parameters, gradients and AdamW state sharded across GPUs, one shard unit per
# Qwen2 / SigLIP layer. With `distributed.strategy: auto` the recipe takes these settings; with
# `strategy: fsdp` it builds the same plugin itself (and this file only sets the process count).
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Qwen2DecoderLayer,SiglipEncoderLayer
  fsdp_reshard_after_forward: true
  fsdp_offload_params: false
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: true
  fsdp_activation_checkpointing: false   # the recipe's model.gradient_checkpointing does this
