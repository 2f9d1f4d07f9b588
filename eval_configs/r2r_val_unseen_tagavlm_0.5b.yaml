# tagavlm eval --config eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml --data-dir $DATA
# TagaVLM-0.5B on R2R val_unseen (2,349 episodes), the authors' evaluation (compat: authors).
# Paper (val_unseen, 0.5B): NE 5.57, OSR 55.09, SR 45.72, SPL 41.91.
# Checkpoint: the authors' released TagaVLM-0.5B (LLaVA-NeXT `llava_qwen` layout; loaded as is, or
# converted once with `tagavlm convert`) in checkpoints/tagavlm-0.5b. Images: their HDF5 of the 36
# MatterSim views per viewpoint (stored BGR; `bgr-as-stored` feeds them exactly as their model was
# trained) and the Matterport skybox strips for visited-node panoramas. For a checkpoint you trained
# with eval_configs/train_stage2_r2r.yaml use checkpoint: runs/train_stage2_r2r/final and the
# image_store section of that file (MapGPT view folder, channel order irrelevant).
agent: tagavlm
split: val_unseen
output: runs/r2r_val_unseen_tagavlm_0.5b
batch_size: 8
max_decisions: 15
agent_options:
  checkpoint: checkpoints/tagavlm-0.5b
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
