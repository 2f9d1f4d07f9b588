# tagavlm demo --config eval_configs/demo.yaml
#
# The embedded demo (`make demo`): a synthetic house world, SAP samples of its train split, a tiny
# TagaVLM and its no-STAR ablation trained from scratch with the SAP recipe, and an evaluation on
# synthetic val_unseen (new houses) next to the random / stop / shortest baselines.
# Sized for about 10 minutes on 2 CPU cores; everything is cached under $TAGAVLM_CACHE or
# .cache/demo (keyed on the config hash), so a second run only evaluates.
# The values equal the defaults of harness_adapters.demo.DemoConfig (a test checks it).
world:
  seed: 0
  seen_houses: 12
  unseen_houses: 8
  train_paths_per_house: 16
  val_paths_per_house: 6
model:
  vocab_size: 1024
  vision: {hidden_size: 64, intermediate_size: 128, num_hidden_layers: 3, num_attention_heads: 4,
           image_size: 48, patch_size: 8}
  text: {hidden_size: 128, intermediate_size: 256, num_hidden_layers: 3, num_attention_heads: 4,
         num_key_value_heads: 2, max_position_embeddings: 4096}
  pool_stride: 2
  star_init: zero
train:
  max_steps: 600
  lr: 0.001
  warmup_ratio: 0.05
  weight_decay: 0.01
  effective_batch_size: 16
  per_device_batch_size: 16
  seed: 0
  num_workers: 1
eval:
  baselines: [random, stop, shortest]
  no_star_ablation: true
  max_episodes: null
  batch_size: 8
  plot_episodes: 4
  seed: 0
output_dir: runs/demo
