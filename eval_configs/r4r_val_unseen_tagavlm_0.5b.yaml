# tagavlm eval --config eval_configs/r4r_val_unseen_tagavlm_0.5b.yaml --data-dir $DATA
# TagaVLM-0.5B zero-shot on R4R val_unseen (made by tagavlm make-r4r): the R2R checkpoint and images
# of eval_configs/r2r_val_unseen_tagavlm_0.5b.yaml (R4R's paths are joined R2R paths on the same
# scans). compat: ours (constrained scoring); the authors evaluated R2R only.
dataset: r4r
agent: tagavlm
split: val_unseen
output: runs/r4r_val_unseen_tagavlm_0.5b
batch_size: 8
max_decisions: 15  # DUET's run_r4r.sh budget (--max_action_len 15): a global action may cross several hops
agent_options:
  checkpoint: checkpoints/tagavlm-0.5b
  image_store:
    kind: hdf5
    path: data/r2r_views.h5
    skybox_root: data/matterport_skybox
    channel_order: bgr-as-stored
    cache_size: 4096
  compat: ours
  device: cuda
  dtype: bfloat16
