# tagavlm demo --config eval_configs/demo.yaml
#
# The embedded demo (`make demo`): a synthetic house world, SAP samples of its train split, a tiny
# TagaVLM and its no-STAR ablation trained from scratch with the SAP recipe, and an evaluation on
# synthetic val_unseen (new houses) next to the random / stop / shortest baselines.
# Sized for about 10 minutes on 2 CPU cores; everything is cached under $TAGAVLM_CACHE or
# .cache/demo (keyed on the config hash), so a second run only evaluates.
# The values equal the defaults of harness_adapters.demo.pipeline.DemoConfig (a test checks it).
world:
  seed: 0
  seen_houses: 40
  unseen_houses: 32
  train_paths_per_house: 24  # paths are cheap (rendering is per house); 24 beat 6 and 12
  val_paths_per_house: 6     # 32 x 6 paths x 3 instructions = 576 val_unseen episodes
  diagonal_edges: false      # candidates inside a room ~90 degrees apart: a doorway shows in one view
model:
  vocab_size: 1024
  vision: {hidden_size: 64, intermediate_size: 128, num_hidden_layers: 3, num_attention_heads: 4,
           image_size: 48, patch_size: 8}
  text: {hidden_size: 128, intermediate_size: 256, num_hidden_layers: 3, num_attention_heads: 4,
         num_key_value_heads: 2, max_position_embeddings: 4096}
  pool_stride: 6            # 6x6 patches -> 1 + newline = 2 visual tokens per node image
  star_init: zero
train:
  max_steps: 600            # about 6 minutes on 2 CPU cores, both variants at once
  lr: 0.001
  warmup_ratio: 0.05
  weight_decay: 0.01
  effective_batch_size: 16
  per_device_batch_size: 16
  seed: 0
  num_workers: 1
  threads: 1                # per variant, whatever the cores: the thread count changes the weights' bytes
  parallel: true            # both variants at once, one process each (1.18x the steps/s on 2 cores)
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
