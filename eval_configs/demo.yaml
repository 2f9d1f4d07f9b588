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
  seen_houses: 40          # many houses, few paths each: 12 x 16 paths let the model memorise layouts
  unseen_houses: 8
  train_paths_per_house: 6
  val_paths_per_house: 6   # 8 x 6 paths x 3 instructions = 144 val_unseen episodes
model:
  vocab_size: 1024
  vision: {hidden_size: 64, intermediate_size: 128, num_hidden_layers: 3, num_attention_heads: 4,
           image_size: 48, patch_size: 8}
  text: {hidden_size: 128, intermediate_size: 256, num_hidden_layers: 3, num_attention_heads: 4,
         num_key_value_heads: 2, max_position_embeddings: 4096}
  pool_stride: 3            # 6x6 patches -> 2x2 + newline = 5 visual tokens per node image
  star_init: zero
train:
  max_steps: 400            # about 4 minutes per model on 2 CPU cores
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
prompt:
  # Trained from scratch, the model gets nothing from the default system prompt's long rules, which
  # were 290 of ~520 tokens per sample; the same PromptConfig drives training and the agent.
  system_prompt: "You are a navigation agent. Follow the instruction in <nav></nav>. Answer <node>i</node> to go to node i, or <stop>."
output_dir: runs/demo
