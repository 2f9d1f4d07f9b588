# tagavlm eval --config eval_configs/reverie_val_unseen_tagavlm_0.5b.yaml --data-dir $DATA
# TagaVLM-0.5B on REVERIE val_unseen (3,521 instructions): navigation as on R2R, then the grounding
# step at the stop viewpoint (docs/BENCHMARKS.md: each visible object cropped from the view where its
# box is largest, answered by constrained scoring over <obj>k</obj>). The R2R checkpoint runs it
# zero-shot; for one fine-tuned on REVERIE (tagavlm build-sap --dataset reverie, then train) set
# checkpoint to its final folder. compat: ours (the authors evaluated R2R only).
dataset: reverie
agent: tagavlm
split: val_unseen
output: runs/reverie_val_unseen_tagavlm_0.5b
batch_size: 8
max_decisions: 15  # DUET's REVERIE budget (run_reverie.sh: --max_action_len 15)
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
