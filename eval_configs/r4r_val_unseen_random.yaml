# tagavlm eval --config eval_configs/r4r_val_unseen_random.yaml --data-dir $DATA
# Seeded random walk on R4R val_unseen (made by tagavlm make-r4r), 5 moves then stop, as on R2R.
# Measured numbers: docs/BENCHMARKS.md.
dataset: r4r
agent: random
split: val_unseen
output: runs/r4r_random_val_unseen
batch_size: 8
max_decisions: 15  # DUET's run_r4r.sh budget (--max_action_len 15)
seed: 0
agent_options:
  max_moves: 5
