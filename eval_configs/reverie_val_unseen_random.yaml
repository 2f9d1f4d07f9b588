# tagavlm eval --config eval_configs/reverie_val_unseen_random.yaml --data-dir $DATA
# Seeded random walk on REVERIE val_unseen, 5 moves then stop, then a uniformly drawn object among
# those visible from the stop viewpoint. Measured numbers: docs/BENCHMARKS.md.
dataset: reverie
agent: random
split: val_unseen
output: runs/reverie_random_val_unseen
batch_size: 8
max_decisions: 15  # DUET's REVERIE budget (run_reverie.sh: --max_action_len 15)
seed: 0
agent_options:
  max_moves: 5
