# accelerate launch --config_file eval_configs/accelerate_ddp.yaml -m harness_adapters.cli train --config eval_configs/train_stage2_r2r.yaml
# Data parallel on 8 GPUs of one machine: every GPU holds the whole model, gradients are averaged.
# Fits the 0.5B model (see README "Training" for the memory arithmetic); the 7B needs FSDP or ZeRO-2.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
