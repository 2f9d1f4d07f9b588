# tagavlm eval --config eval_configs/r2r_val_seen_tagavlm_7b.yaml --data-dir $DATA
# TagaVLM-7B on R2R val_seen (1,021 episodes), the authors' evaluation (compat: authors).
# The paper reports val_unseen only (see r2r_val_unseen_tagavlm_7b.yaml).
# Checkpoint: the authors' released TagaVLM-7B (LLaVA-NeXT `llava_qwen` layout; loaded as is, or
# converted once with `tagavlm convert`) in checkpoints/tagavlm-7b. Images: their HDF5 of the 36
# MatterSim views per viewpoint (stored BGR; `bgr-as-stored` feeds them exactly as their model was
# trained) and the Matterport skybox strips for visited-node panoramas. For a checkpoint you trained
# with eval_configs/train_stage2_r2r.yaml use checkpoint: runs/train_stage2_r2r/final and the
# image_store section of that file (MapGPT view folder, channel order irrelevant).
# 7B in bf16: about 16 GB of weights. Scoring copies a prompt's KV cache (about 57 KB per token,
# 170 MB at 3,000 tokens) once per answer scored together, so continuation_batch_size is 16 here.
agent: tagavlm
split: val_seen
output: runs/r2r_val_seen_tagavlm_7b
batch_size: 4
max_decisions: 15
agent_options:
  checkpoint: checkpoints/tagavlm-7b
  image_store:
    kind: hdf5
    path: data/r2r_views.h5
    skybox_root: data/matterport_skybox
    channel_order: bgr-as-stored
    cache_size: 4096
  # The authors' evaluation of their release (docs/FIDELITY.md): their system prompt, node order,
  # FloydGraph fp16 distances, free generation with their parsing and decode-time STAR bias, walk
  # back to the start at the budget. compat: ours = constrained scoring and our fixes.
  compat: authors
  device: cuda
  dtype: float16  # as their evaluation ran; bfloat16 with compat: ours
  continuation_batch_size: 16
